"""``vias-critic``: cache maintenance, critic audits, and a demo on the toy corridor.

    vias-critic cache export --cache runs/critic.sqlite critic_cache.jsonl
    vias-critic cache import --cache runs/critic.sqlite critic_cache.jsonl
    vias-critic cache info   --cache runs/critic.sqlite
    vias-critic cache verify --cache runs/critic.sqlite
    vias-critic audit runs/my_run [--plot calibration.png] [--json audit.json]
    vias-critic demo --spec sim-noisy --mode v [--cache runs/demo.sqlite] [--log-dir runs/demo]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from vias.training.critic.backends import BackendConfigError
from vias.training.critic.cache import CacheError, CriticCache
from vias.training.critic.templates import TemplateError


def _cmd_cache(args: argparse.Namespace) -> int:
    if args.action != "import" and not Path(args.cache).is_file():
        # Opening would create an empty cache, and "0 rows" would hide a mistyped path.
        raise FileNotFoundError(f"no critic cache at {args.cache}")
    with CriticCache(args.cache) as cache:
        if args.action == "export":
            n = cache.export_jsonl(args.file)
            print(f"exported {n} rows from {args.cache} to {args.file}")
        elif args.action == "import":
            added, present = cache.import_jsonl(args.file)
            print(f"imported {added} new rows into {args.cache} ({present} already present)")
        elif args.action == "verify":
            n = cache.verify()
            print(f"{args.cache}: ok, {n} rows pass PRAGMA integrity_check and their checksums")
        else:
            counts = Counter((r.backend, r.model, r.template_version) for r in cache.iter_rows())
            print(f"{args.cache}: {sum(counts.values())} rows")
            for (backend, model, version), n in sorted(counts.items()):
                print(f"  {n:>8}  {backend}  {model}  {version}")
    return 0


def _cmd_audit(args: argparse.Namespace) -> int:
    from vias.training.critic.audit import audit_records, format_report, plot_calibration
    from vias.training.critic.log import read_critic_log, read_prompts

    records = read_critic_log(args.path)
    report = audit_records(records, read_prompts(args.path))
    print(format_report(report))
    if args.plot:
        plot_calibration(report, records, args.plot)
        print(f"calibration plot written to {args.plot}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(_finite(report.as_dict()), fh, indent=2)
        print(f"audit written to {args.json}")
    return 0


def _finite(x):
    """NaN (e.g. a correlation with too few records) becomes null: the file stays strict JSON."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_finite(v) for v in x]
    return x


def _cmd_demo(args: argparse.Namespace) -> int:
    from vias.training.critic.base import CriticMode
    from vias.training.critic.factory import make_critic
    from vias.training.critic.log import CriticLogWriter
    from vias.training.critic.toy_domain import CorridorDomain

    domain = CorridorDomain()
    mode = CriticMode(args.mode)
    critic = make_critic(args.spec, domain, mode, seed=args.seed, cache_path=args.cache, batch_size=args.batch_size)
    items = domain.items(mode)
    result = critic.evaluate(items)
    truth = [domain.privileged_value(it, mode) for it in items]
    print(f"backend: {critic.backend_name}   mode: {mode.value}   items: {len(items)}")
    print("item                                 true    f      parsed  raw answer")
    for it, t, v, p in zip(items, truth, result.values, result.provenance):
        label = f"cell {it.observation.position}" + ("" if it.action is None else f", {domain.describe_action(it.action)}")
        print(f"  {label:<34} {t:5.3f}  {v:5.3f}  {str(p.parsed):<6}  {p.raw_answer!r}")
    err = [abs(t - v) for t, v, p in zip(truth, result.values, result.provenance) if p.parsed]
    if err:
        print(f"mean |f - true| over parsed answers: {sum(err) / len(err):.3f}")
    if args.log_dir:
        with CriticLogWriter(args.log_dir) as log:
            # The corridor's true value is its discounted return under the optimal policy.
            log.write_result(0, result, observed_returns=truth)
        print(f"critic log written to {log.path}")
    print()
    print(critic.summary_table())
    critic.close()
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vias-critic", description="VIAS critic tools (cache, audit, demo).")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("cache", help="export, import, summarise (info) or check (verify) a critic cache (SQLite)")
    csub = c.add_subparsers(dest="action", required=True)
    for action, help_text in (("export", "write every row to a JSONL file"),
                              ("import", "add the rows of a JSONL export (existing keys are kept)"),
                              ("info", "count rows per backend, model and template version"),
                              ("verify", "check the whole file: SQLite integrity and every row's checksum")):
        ca = csub.add_parser(action, help=help_text)
        ca.add_argument("--cache", required=True, help="path of the SQLite cache file")
        if action in ("export", "import"):
            ca.add_argument("file", help="JSONL file to write (export) or read (import)")
        ca.set_defaults(func=_cmd_cache)

    a = sub.add_parser("audit", help="correlation, calibration and cost of the critic used in a run")
    a.add_argument("path", help="a run directory (searched for critic_log*.jsonl) or one log file")
    a.add_argument("--plot", help="write a PNG calibration plot here")
    a.add_argument("--json", help="write the audit as JSON here")
    a.set_defaults(func=_cmd_audit)

    d = sub.add_parser("demo", help="evaluate every state of the toy corridor and print the values")
    d.add_argument("--spec", default="sim-noisy", help="critic spec (default: sim-noisy, a SIMULATED critic)")
    d.add_argument("--mode", default="v", choices=("v", "q"))
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--batch-size", type=int, default=16)
    d.add_argument("--cache", default=None, help="SQLite cache path (default: in memory)")
    d.add_argument("--log-dir", default=None, help="also write a critic_log.jsonl here")
    d.set_defaults(func=_cmd_demo)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (CacheError, BackendConfigError, TemplateError, OSError, ValueError) as exc:
        # OSError: a path that is a folder, unreadable or on a full disk (FileNotFoundError is one)
        print(f"vias-critic: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
