"""``vias-critic audit``: how good was the critic a run actually used, and what did it cost?

Reads a critic log (see :mod:`vias.training.critic.log`) and reports

* correlation of ``f`` with the learner's own value estimate and with the observed discounted
  return (Pearson and Spearman), on the records where those are known;
* calibration: 10 equal-width bins of ``f`` over [0, 1], with the count, the mean ``f`` and the
  mean observed return in each;
* validity and cache efficiency: parsed and cache-hit fractions;
* tokens paid for and estimated cost per backend (prices from the estimate table in accounting.py);
  a cache hit costs nothing, so its record's token counts are not added.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from vias.training.critic.accounting import estimate_cost_usd, price_for
from vias.training.critic.log import read_critic_log, read_prompts

N_BINS = 10


def pearson(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 2 or np.std(x) == 0 or np.std(y) == 0:
        return math.nan
    return float(np.corrcoef(x, y)[0, 1])


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks from 0 (ties share the mean rank), as Spearman's rho needs; O(n log n): a
    VIAS-PPO log holds ~450k continuous values, on which a loop over distinct values took minutes."""
    x = np.asarray(x)
    values, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    first = np.cumsum(counts) - counts  # the rank of each distinct value's first element
    return (first + (counts - 1) / 2.0)[inverse.reshape(-1)].astype(float)


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    return pearson(_ranks(x), _ranks(y)) if len(x) >= 2 else math.nan


@dataclass
class CalibrationBin:
    lo: float
    hi: float
    count: int  # records with an observed return in this bin
    mean_f: float  # over every record whose f falls in this bin
    mean_return: float  # over the records with an observed return
    n_records: int = 0  # every record whose f falls in this bin
    n_learned: int = 0  # records with a learned value in this bin
    mean_learned: float = math.nan  # the learner's own estimate, in its units (PPO's V is not in [0, 1])


@dataclass
class AuditReport:
    n_records: int
    n_with_learned: int
    n_with_return: int
    corr_f_learned_pearson: float
    corr_f_learned_spearman: float
    corr_f_return_pearson: float
    corr_f_return_spearman: float
    parsed_fraction: float
    cache_hit_fraction: float
    bins: list[CalibrationBin] = field(default_factory=list)
    per_backend: dict[str, dict[str, float]] = field(default_factory=dict)
    total_cost_usd: float = 0.0
    n_with_prompt: int = 0  # records whose prompt text is recovered from critic_prompts*.jsonl, hash checked

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _backend_price(backend: str) -> tuple[float, float] | None:
    if backend.startswith("simulated"):
        return (0.0, 0.0)
    _, _, model = backend.partition(":")
    return price_for(model)


def _bin_of(f: np.ndarray) -> np.ndarray:
    # The epsilon keeps 0.7 (stored as 0.69999999 by a float32 round trip) in the [0.7, 0.8) bin.
    return np.clip(np.floor(np.asarray(f, dtype=float) * N_BINS + 1e-6).astype(int), 0, N_BINS - 1)


def audit_records(records: list[dict[str, Any]], prompts: dict[str, str] | None = None) -> AuditReport:
    """``prompts``: the recovered prompt texts (:func:`read_prompts`); a record counts as having a
    recoverable prompt only if its ``prompt_sha256`` is among them (None: none is recoverable)."""
    if not records:
        raise ValueError("the critic log has no records")
    f = np.array([float(r["f"]) for r in records])
    lv = [(float(r["f"]), float(r["learned_value"])) for r in records if r.get("learned_value") is not None]
    rt = [(float(r["f"]), float(r["observed_return"])) for r in records if r.get("observed_return") is not None]
    lv_a, rt_a = np.array(lv).reshape(-1, 2), np.array(rt).reshape(-1, 2)

    bins = []
    f_bin, rt_bin, lv_bin = _bin_of(f), _bin_of(rt_a[:, 0]), _bin_of(lv_a[:, 0])
    for b in range(N_BINS):
        sel_f, sel_rt, sel_lv = f[f_bin == b], rt_a[rt_bin == b], lv_a[lv_bin == b]
        bins.append(CalibrationBin(
            b / N_BINS, (b + 1) / N_BINS, int(len(sel_rt)),
            float(sel_f.mean()) if len(sel_f) else math.nan,
            float(sel_rt[:, 1].mean()) if len(sel_rt) else math.nan,
            n_records=int(len(sel_f)), n_learned=int(len(sel_lv)),
            mean_learned=float(sel_lv[:, 1].mean()) if len(sel_lv) else math.nan,
        ))

    per_backend: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for r in records:
        d = per_backend[str(r.get("backend", ""))]
        hit = bool(r.get("cache_hit", False))
        d["records"] += 1
        d["cache_hits"] += hit
        d["invalid"] += not bool(r.get("parsed", True))
        if not hit:  # a hit's record repeats the stored answer's token counts, which were paid for once, earlier
            d["tokens_in"] += int(r.get("tokens_in", 0) or 0)
            d["tokens_out"] += int(r.get("tokens_out", 0) or 0)
    total = 0.0
    for backend, d in per_backend.items():
        price = _backend_price(backend)
        d["cost_usd"] = estimate_cost_usd(price, int(d["tokens_in"]), int(d["tokens_out"]))
        d["cost_known"] = float(price is not None)
        total += d["cost_usd"]

    return AuditReport(
        n_records=len(records), n_with_learned=len(lv_a), n_with_return=len(rt_a),
        corr_f_learned_pearson=pearson(lv_a[:, 0], lv_a[:, 1]) if len(lv_a) else math.nan,
        corr_f_learned_spearman=spearman(lv_a[:, 0], lv_a[:, 1]) if len(lv_a) else math.nan,
        corr_f_return_pearson=pearson(rt_a[:, 0], rt_a[:, 1]) if len(rt_a) else math.nan,
        corr_f_return_spearman=spearman(rt_a[:, 0], rt_a[:, 1]) if len(rt_a) else math.nan,
        parsed_fraction=float(np.mean([bool(r.get("parsed", True)) for r in records])),
        cache_hit_fraction=float(np.mean([bool(r.get("cache_hit", False)) for r in records])),
        bins=bins, per_backend={k: dict(v) for k, v in per_backend.items()}, total_cost_usd=total,
        n_with_prompt=sum(1 for r in records if r.get("prompt_sha256") and r["prompt_sha256"] in (prompts or {})),
    )


def audit_path(path: str | os.PathLike) -> AuditReport:
    return audit_records(read_critic_log(path), read_prompts(path))


def _fmt(x: float, spec: str = ".3f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and math.isnan(x)) else format(x, spec)


def format_report(rep: AuditReport) -> str:
    lines = [
        f"critic audit: {rep.n_records} records ({rep.n_with_learned} with a learned value, "
        f"{rep.n_with_return} with an observed return)",
        "",
        "correlation of f with        pearson   spearman",
        f"  learned value              {_fmt(rep.corr_f_learned_pearson):>7}   {_fmt(rep.corr_f_learned_spearman):>8}",
        f"  observed discounted return {_fmt(rep.corr_f_return_pearson):>7}   {_fmt(rep.corr_f_return_spearman):>8}",
        "",
        "calibration (bins of f)  records   mean f   with return   mean return   mean learned value",
    ]
    for b in rep.bins:
        lines.append(f"  [{b.lo:.1f}, {b.hi:.1f}{']' if b.hi >= 1 else ')'}             {b.n_records:>7}   "
                     f"{_fmt(b.mean_f):>6}   {b.count:>11}   {_fmt(b.mean_return):>11}   {_fmt(b.mean_learned):>18}")
    if rep.n_with_return == 0:
        lines += ["", "no observed returns in this log (observed_return is null everywhere): agreement with the "
                      "return is not available; f is compared with the learned value only"]
    if rep.n_with_learned == 0:
        lines += ["", "no learned values in this log: agreement with the learner is not available"]
    lines += [
        "",
        f"parsed: {100 * rep.parsed_fraction:.1f} %   cache hits: {100 * rep.cache_hit_fraction:.1f} %   "
        f"records with a recoverable prompt: {rep.n_with_prompt}",
        "",
        "backend                         records   hits   invalid   tokens in   tokens out   est. cost",
    ]
    for backend, d in sorted(rep.per_backend.items()):
        cost = f"${d['cost_usd']:.4f}" if d["cost_known"] else "unknown"
        lines.append(f"  {backend[:30]:<30} {int(d['records']):>7} {int(d['cache_hits']):>6} {int(d['invalid']):>9} "
                     f"{int(d['tokens_in']):>11} {int(d['tokens_out']):>12}   {cost}")
    lines.append(f"total estimated cost: ${rep.total_cost_usd:.4f} (prices are estimates; see accounting.py)")
    return "\n".join(lines)


def plot_calibration(rep: AuditReport, records: list[dict[str, Any]], out_png: str | os.PathLike) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Against the observed return where the log has one; otherwise against the learned value
    # (a PPO run logs V but no per-state return).
    use_return = rep.n_with_return > 0
    key, label = ("observed_return", "observed discounted return") if use_return else ("learned_value", "learned value")
    corr = rep.corr_f_return_pearson if use_return else rep.corr_f_learned_pearson
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
    centres = [(b.lo + b.hi) / 2 for b in rep.bins]
    means = [b.mean_return if use_return else b.mean_learned for b in rep.bins]
    ax0.bar(centres, [b.count if use_return else b.n_learned for b in rep.bins], width=0.09, color="0.85",
            label="count")
    ax0.set_xlabel("critic feedback f (bin)")
    ax0.set_ylabel(f"records with a {label}")
    ax0b = ax0.twinx()
    ax0b.plot(centres, means, "o-", color="C0", label=f"mean {label}")
    ax0b.set_ylabel(f"mean {label}")
    ax0.set_title("calibration")
    pts = [(float(r["f"]), float(r[key])) for r in records if r.get(key) is not None]
    if pts:
        a = np.array(pts)
        ax1.scatter(a[:, 0], a[:, 1], s=6, alpha=0.4)
    ax1.set_xlabel("critic feedback f")
    ax1.set_ylabel(label)
    ax1.set_title(f"f vs {label} (pearson {_fmt(corr, '.2f')})")
    fig.tight_layout()
    fig.savefig(out_png, dpi=100)
    plt.close(fig)
