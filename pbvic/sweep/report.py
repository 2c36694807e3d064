"""A sweep's report: ``report.json``, ``report.md`` and the figures a person looks at.

Success is a stable run whose steady force is within the sweep's bound; its rate comes with a Wilson 95 %
interval (scipy's ``binomtest``). The sensitivity of the force error to each swept parameter (each component
of a vector) is Spearman's rank correlation, which needs no model of the dependence and is robust to the
heavy tails a few bad runs give; a variance-based index would need a sampling design (Saltelli) that a
plain Monte-Carlo sweep does not have.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np

from pbvic.stats import percentiles

__all__ = ["build_report", "failure_kind", "scalar_columns", "write_report"]

WORST_SHOWN = 8


def failure_kind(r: dict) -> str | None:
    """A failed run's reason without its numbers (times, forces): the counts group like with like."""
    if r.get("success"):
        return None
    reason = str(r.get("reason") or "unknown")
    reason = reason.split("\n")[0]
    if reason.startswith("invalid scenario: "):
        reason = "invalid scenario: " + reason.split(": ", 2)[-1]
    reason = re.sub(r"\s*at t = [-+0-9.e]+ s", "", reason)
    reason = re.sub(r"[-+]?\d+(\.\d+)?(e[-+]?\d+)?", "#", reason)
    return re.sub(r"\s+", " ", reason).strip(" :")


def scalar_columns(results: list[dict]) -> dict[str, np.ndarray]:
    """Each numeric swept value as a column (a vector's components as ``key[i]``); NaN where not numeric."""
    cols: dict[str, list] = {}
    for r in results:
        for key, v in r.get("values", {}).items():
            if isinstance(v, bool):
                v = float(v)
            if isinstance(v, (int, float)):
                cols.setdefault(key, []).append(float(v))
            elif isinstance(v, list) and v and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                for i, x in enumerate(v):
                    cols.setdefault(f"{key}[{i}]", []).append(float(x))
    n = len(results)
    return {k: np.asarray(v) for k, v in cols.items() if len(v) == n and np.ptp(v) > 0}


def categorical_outcomes(results: list[dict]) -> dict[str, list[dict]]:
    """For each swept value that is not a number (a choice of fault, of measurement set): runs and successes
    per value, the table a rank correlation cannot give."""
    out: dict[str, dict[str, list[int]]] = {}
    for r in results:
        for key, v in r.get("values", {}).items():
            numeric = isinstance(v, (int, float)) or (isinstance(v, list) and v and
                                                      all(isinstance(x, (int, float)) for x in v))
            if numeric:
                continue
            label = json.dumps(v, sort_keys=True)
            cell = out.setdefault(key, {}).setdefault(label, [0, 0])
            cell[0] += 1
            cell[1] += bool(r.get("success"))
    return {k: [{"value": json.loads(lbl), "runs": n, "successes": ok} for lbl, (n, ok) in sorted(v.items())]
            for k, v in out.items()}


def _dist(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0}
    return {"n": int(x.size), "mean": float(np.mean(x)), "std": float(np.std(x)), "min": float(np.min(x)),
            **percentiles(x, (5, 50, 95), with_max=True, with_n=False),
            **percentiles(np.abs(x), (95,), prefix="abs_", with_n=False)}


def build_report(sweep_doc: dict, results: dict[int, dict], out: Path, wall_time_s: float | None = None) -> dict:
    from scipy.stats import binomtest, spearmanr

    rs = [results[i] for i in sorted(results)]
    n = len(rs)
    ok = sum(bool(r.get("success")) for r in rs)
    ci = binomtest(ok, n).proportion_ci(confidence_level=0.95, method="wilson") if n else None
    fe = np.array([_num(r.get("force_error_N")) for r in rs])
    kinds = Counter(k for k in (failure_kind(r) for r in rs) if k)
    cols = scalar_columns(rs)
    sens = []
    ran = np.array([r.get("status") == "ok" and math.isfinite(_num(r.get("force_error_N"))) for r in rs])
    for key, x in cols.items():
        if ran.sum() < 3 or np.ptp(x[ran]) == 0:
            continue
        rho, p = spearmanr(x[ran], fe[ran])
        rho_abs, p_abs = spearmanr(x[ran], np.abs(fe[ran]))
        sens.append({"parameter": key, "spearman_force_error": float(rho), "p_value": float(p),
                     "spearman_abs_force_error": float(rho_abs), "p_value_abs": float(p_abs)})
    sens.sort(key=lambda s: -abs(s["spearman_abs_force_error"]) if math.isfinite(s["spearman_abs_force_error"]) else 0)
    worst = sorted(rs, key=lambda r: (bool(r.get("success")), -_badness(r)))[:WORST_SHOWN]
    rep = {
        "sweep": sweep_doc["spec"]["name"], "source": sweep_doc.get("source"), "hash": sweep_doc.get("hash"),
        "runs": n, "successes": ok, "success_rate": ok / n if n else float("nan"),
        "success_rate_ci95": [float(ci.low), float(ci.high)] if ci is not None else None,
        "force_error_bound_N": sweep_doc["spec"]["force_error_bound_N"],
        "render": sweep_doc["spec"]["render"],
        "status": dict(Counter(r.get("status") for r in rs)),
        "failures": dict(kinds.most_common()),
        "force_error_N": _dist(fe),
        "offset_error_mm": _dist(np.array([_num(r.get("offset_error_mm")) for r in rs])),
        "normal_error_deg": _dist(np.array([_num(r.get("normal_error_deg")) for r in rs])),
        "hold_start_s": _dist(np.array([_num(r.get("hold_start_s")) for r in rs])),
        "run_wall_time_s": _dist(np.array([_num(r.get("wall_time_s")) for r in rs])),
        "sensitivity": sens,
        "by_value": categorical_outcomes(rs),
        "worst": [{"index": r["index"], "seed": r["seed"], "success": bool(r.get("success")),
                   "reason": r.get("reason"), "force_error_N": _num(r.get("force_error_N")),
                   "values": r.get("values"), "replay": f"pbvic sweep --replay {out} {r['index']}",
                   "scenario": f"{out}/runs/{r['index']:04d}.toml"} for r in worst],
        "sweep_wall_time_s": wall_time_s,
    }
    return rep


def _num(v) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else float("nan")


def _badness(r: dict) -> float:
    e = abs(_num(r.get("force_error_N")))
    return e if math.isfinite(e) else math.inf


def write_report(sweep_doc: dict, results: dict[int, dict], out: Path, wall_time_s: float | None = None) -> dict:
    out = Path(out)
    rep = build_report(sweep_doc, results, out, wall_time_s)
    (out / "report.json").write_text(json.dumps(rep, indent=1, default=_json_default), encoding="utf-8")
    figures = _figures(rep, results, out)
    (out / "report.md").write_text(_markdown(rep, figures), encoding="utf-8")
    return rep


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o).__name__)


def _markdown(rep: dict, figures: list[str]) -> str:
    lo, hi = rep["success_rate_ci95"] or (float("nan"), float("nan"))
    lines = [f"# Sweep `{rep['sweep']}` ({rep['source']})", "",
             f"- runs: {rep['runs']} ({'rendered' if rep['render'] else 'feature-level camera'}), "
             f"status {rep['status']}",
             f"- **success** (stable and |force error| ≤ {rep['force_error_bound_N']:g} N): {rep['successes']}/"
             f"{rep['runs']} = {100 * rep['success_rate']:.1f} % (95 % CI {100 * lo:.1f}–{100 * hi:.1f} %)"]
    if rep.get("sweep_wall_time_s") is not None:
        lines.append(f"- wall time of the last invocation: {rep['sweep_wall_time_s']:.0f} s")
    lines += ["", "## Distributions", "", "| quantity | n | mean | std | p5 | p50 | p95 | max | |x| p95 |",
              "|---|---|---|---|---|---|---|---|---|"]
    for key, label in (("force_error_N", "force error [N]"), ("offset_error_mm", "surface offset error [mm]"),
                       ("normal_error_deg", "normal error [°]"), ("hold_start_s", "hold reached at [s]"),
                       ("run_wall_time_s", "run wall time [s]")):
        d = rep[key]
        if d.get("n"):
            lines.append(f"| {label} | {d['n']} | {d['mean']:.3f} | {d['std']:.3f} | {d['p5']:.3f} | {d['p50']:.3f} "
                         f"| {d['p95']:.3f} | {d['max']:.3f} | {d['abs_p95']:.3f} |")
    lines += ["", "## Failures", ""]
    lines += [f"- {c} × {k}" for k, c in rep["failures"].items()] or ["- none"]
    lines += ["", "## Sensitivity of the force error (Spearman rank correlation)", "",
              "| parameter | ρ(error) | p | ρ(|error|) | p |", "|---|---|---|---|---|"]
    for s in rep["sensitivity"]:
        lines.append(f"| `{s['parameter']}` | {s['spearman_force_error']:+.2f} | {s['p_value']:.2g} | "
                     f"{s['spearman_abs_force_error']:+.2f} | {s['p_value_abs']:.2g} |")
    for key, rows in rep["by_value"].items():
        lines += ["", f"## Success by `{key}`", "", "| value | runs | successes |", "|---|---|---|"]
        lines += [f"| `{json.dumps(r['value'])}` | {r['runs']} | {r['successes']} |" for r in rows]
    lines += ["", "## Worst runs", "", "| run | seed | success | force error [N] | reason | replay |",
              "|---|---|---|---|---|---|"]
    for w in rep["worst"]:
        lines.append(f"| {w['index']} | {w['seed']} | {w['success']} | {w['force_error_N']:.3f} | "
                     f"{(w['reason'] or '').splitlines()[0][:90] if w['reason'] else ''} | `{w['replay']}` |")
    lines += ["", "Parameters of the worst runs:", ""]
    lines += [f"- run {w['index']}: `{json.dumps(w['values'])}`" for w in rep["worst"]]
    lines += [""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)


def _figures(rep: dict, results: dict[int, dict], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rs = [results[i] for i in sorted(results)]
    ok = np.array([bool(r.get("success")) for r in rs])
    written = []

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for ax, (key, label) in zip(axes, (("force_error_N", "force error [N]"),
                                       ("offset_error_mm", "surface offset error [mm]"),
                                       ("normal_error_deg", "normal error [°]"))):
        x = np.array([_num(r.get(key)) for r in rs])
        x = x[np.isfinite(x)]
        if x.size:
            ax.hist(x, bins=min(40, max(5, x.size // 4)), color="tab:blue", alpha=0.8)
        if key == "force_error_N":
            b = rep["force_error_bound_N"]
            for s in (-b, b):
                ax.axvline(s, color="tab:red", ls="--", lw=1)
        ax.set_xlabel(label)
        ax.set_ylabel("runs")
    fig.suptitle(f"{rep['sweep']}: {rep['successes']}/{rep['runs']} succeeded")
    fig.tight_layout()
    fig.savefig(out / "distributions.png", dpi=110)
    plt.close(fig)
    written.append("distributions.png")

    cols = scalar_columns(rs)
    fe = np.array([_num(r.get("force_error_N")) for r in rs])
    if cols:
        keys = [s["parameter"] for s in rep["sensitivity"]] or list(cols)
        keys += [k for k in cols if k not in keys]
        nc = min(4, len(keys))
        nr = math.ceil(len(keys) / nc)
        fig, axes = plt.subplots(nr, nc, figsize=(3.4 * nc, 2.9 * nr), squeeze=False)
        rho = {s["parameter"]: s["spearman_abs_force_error"] for s in rep["sensitivity"]}
        for ax, key in zip(axes.flat, keys):
            x = cols[key]
            ax.scatter(x[ok], fe[ok], s=8, c="tab:blue", label="success")
            ax.scatter(x[~ok], np.where(np.isfinite(fe[~ok]), fe[~ok], 0.0), s=14, c="tab:red", marker="x",
                       label="failure (no force: at 0)")
            ax.set_xlabel(key + (f"  ρ|e|={rho[key]:+.2f}" if key in rho else ""), fontsize=8)
            ax.set_ylabel("force error [N]", fontsize=8)
        for ax in list(axes.flat)[len(keys):]:
            ax.axis("off")
        axes.flat[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "force_error_vs_parameters.png", dpi=110)
        plt.close(fig)
        written.append("force_error_vs_parameters.png")
    if len(cols) >= 2:
        a, b = ([s["parameter"] for s in rep["sensitivity"]] + list(cols))[:2] if len(rep["sensitivity"]) >= 2 \
            else list(cols)[:2]
        fig, ax = plt.subplots(figsize=(5.2, 4.4))
        ax.scatter(cols[a][ok], cols[b][ok], s=10, c="tab:blue", label="success")
        ax.scatter(cols[a][~ok], cols[b][~ok], s=22, c="tab:red", marker="x", label="failure")
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.set_title("failures over the two most influential parameters", fontsize=9)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "failure_map.png", dpi=110)
        plt.close(fig)
        written.append("failure_map.png")
    return written
