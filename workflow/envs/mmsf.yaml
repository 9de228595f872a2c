# Software of every rule under `snakemake --sdm conda`: the dependencies of the mmsf package (the
# ranges of pyproject.toml, from PyPI). mmsf itself runs from this checkout: common.smk puts the
# repository on PYTHONPATH, so a rule never runs some other installed copy of the package.
channels:
  - conda-forge
  - nodefaults
dependencies:
  - python =3.11
  - pip
  - pip:
      - torch>=2.2,<3
      - numpy>=1.26,<3
      - opencv-python-headless>=4.8,<5
      - h5py>=3.10
      - webdataset>=0.2.86,<2
      - pyyaml>=6
      - tqdm>=4.66
      - jsonschema>=4.20
      - tensorboard>=2.15
