# Resources and launch helpers of the train and finetune rules (workflow/rules/train.smk).
#
# Resources: one process per GPU (train.gpus), or on CPU `--set-resources train:ranks=N finetune:ranks=N`
# for N gloo ranks; the job's threads (train.threads) are split evenly between its ranks. Memory scales
# with the threads and doubles on each retry (a job SLURM killed for memory gets twice as much).
TRAIN_RESOURCES = {
    "gpu": config["train"]["gpus"],
    "ranks": max(config["train"]["gpus"], 1),
    "mem_mb": lambda wildcards, threads, attempt: 4000 * threads * attempt,
    "runtime": 4320,
}


def rank_threads(wildcards, threads, resources):
    """--threads of each rank: the job's threads split evenly (torchrun starts `ranks` processes)."""
    if resources.gpu and resources.ranks != resources.gpu:
        raise ValueError(f"train.gpus is {resources.gpu} but the ranks resource is {resources.ranks}: "
                         "a GPU job runs one rank per GPU")
    return max(1, threads // resources.ranks)
