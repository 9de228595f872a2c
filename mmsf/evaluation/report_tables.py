"""An evaluation's ``metrics.json`` as a small self-contained HTML page (for people and for the
Snakemake report): the devkit outlier table, flow EPE, depth errors, temporal consistency, runtime and
the diagnostics of the time steps."""

from __future__ import annotations

import html

from mmsf.evaluation.metrics import METRICS, REGIONS

_STYLE = (
    "body{font-family:sans-serif;font-size:14px;margin:1em}"
    "table{border-collapse:collapse;margin:0.6em 0}"
    "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
    "th{background:#eee}td.l,th.l{text-align:left}caption{text-align:left;font-weight:bold}"
)


def _fmt(value, digits: int = 2) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return html.escape(str(value))


def _devkit_table(summary: dict, caption: str) -> list[str]:
    out = [f"<table><caption>{html.escape(caption)}</caption><tr><th class='l'>GT</th>"]
    out += [f"<th>{m}-{r}</th>" for m in METRICS for r in REGIONS] + ["</tr>"]
    for split in ("occ", "noc", "occ_result", "noc_result"):
        if split not in summary:
            continue
        out.append(f"<tr><td class='l'>{split}</td>")
        out += [f"<td>{_fmt(summary[split][m][r])}</td>" for m in METRICS for r in REGIONS]
        out.append("</tr>")
    out.append("</table>")
    return out


def metrics_html(summary: dict, *, title: str) -> str:
    """The HTML page of one ``mmsf evaluate`` summary (``metrics.json``)."""
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'>", f"<title>{html.escape(title)}</title>",
             f"<style>{_STYLE}</style></head><body>", f"<h3>{html.escape(title)}</h3>"]
    parts.append(f"<p>{summary['num_images']} images, density {_fmt(summary.get('density'))} %, "
                 f"KITTI devkit outlier rates in %; flip post-processing: "
                 f"{_fmt(summary.get('flip_postprocess'))}; "
                 f"network input {_fmt(summary.get('input_hw'))}</p>")
    parts += _devkit_table(summary, "benchmark: clip 07..11, last time step (10 -> 11)")
    d, epe = summary.get("depth") or {}, summary.get("EPE") or {}
    tc = (summary.get("temporal_consistency") or {}).get("aepe_m")
    runtime = summary.get("runtime") or {}
    rows = [("flow EPE occ / noc (px)", f"{_fmt(epe.get('occ'), 3)} / {_fmt(epe.get('noc'), 3)}"),
            ("depth abs rel / sq rel / rmse (m)",
             f"{_fmt(d.get('abs_rel'), 4)} / {_fmt(d.get('sq_rel'), 4)} / {_fmt(d.get('rmse'), 3)}"),
            ("temporal consistency AEPE (m)", _fmt(tc, 4)),
            ("runtime per time step (s)", f"{_fmt(runtime.get('per_time_step_s'), 4)} "
                                          f"({_fmt(runtime.get('device_name'))})")]
    parts.append("<table>" + "".join(f"<tr><td class='l'>{html.escape(k)}</td><td>{v}</td></tr>"
                                     for k, v in rows) + "</table>")
    diagnostics = summary.get("diagnostics")
    if diagnostics:
        parts.append("<table><caption>diagnostics: the same GT 10 -> 11 from the time step centred on "
                     "frame 10 of each clip (occ GT, all regions, %)</caption><tr><th class='l'>clip</th>"
                     "<th class='l'>time step</th><th>D1</th><th>D2</th><th>Fl</th><th>SF</th>"
                     "<th>mean |flow| (px)</th><th>mean |GT flow| (px)</th><th>mean cosine</th></tr>")
        for entry in diagnostics.values():
            f, occ = entry["flow_stats"], entry["occ"]
            parts.append(
                f"<tr><td class='l'>{entry['frames'][0]:02d}..{entry['frames'][-1]:02d}</td>"
                f"<td class='l'>{entry['position']} ({entry['time_step'] + 1} of {entry['time_steps']})</td>"
                + "".join(f"<td>{_fmt(occ[m]['all'])}</td>" for m in METRICS)
                + f"<td>{_fmt(f['mean_pred_flow_px'])}</td><td>{_fmt(f['mean_gt_flow_px'])}</td>"
                f"<td>{_fmt(f['mean_cosine'], 3)}</td></tr>")
        parts.append("</table>")
    motion = summary.get("motion")
    if motion:
        parts.append(f"<table><caption>camera and object motion ({motion['num_images']} images, "
                     f"{motion['unreliable']} unreliable; reference: the rigid fit to the GT scene flow of "
                     f"background pixels; {html.escape(motion['units'])})</caption><tr><th class='l'></th>"
                     "<th>t err (m)</th><th>t err rel</th><th>rot err (deg)</th><th>mask IoU</th>"
                     "<th>mask F1</th><th>speed err (m/s)</th><th>objects matched</th></tr>")
        for name in ("prediction", "static_baseline"):
            m = motion[name]
            parts.append(f"<tr><td class='l'>{name.replace('_', ' ')}</td>"
                         + "".join(f"<td>{_fmt(m[key], 3)}</td>" for key in (
                             "translation_m", "translation_relative", "rotation_deg", "mask_iou", "mask_f1",
                             "speed_error_mps"))
                         + f"<td>{m['objects_matched']} / {m['objects']}</td></tr>")
        parts.append("</table>")
    parts.append(f"<p>checkpoint {html.escape(str(summary.get('checkpoint')))} (sha256 "
                 f"{html.escape(str(summary.get('checkpoint_sha256', ''))[:12])}...)</p></body></html>")
    return "\n".join(parts)
