"""The critic log format, the audit numbers, and the vias-critic command line."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vias.training.critic import CriticLogWriter, CriticMode, make_critic, read_critic_log
from vias.training.critic.audit import N_BINS, audit_path, audit_records, spearman
from vias.training.critic.cli import main as cli_main


def write_log(path, fs, learned=None, returns=None, **kw):
    with CriticLogWriter(path) as log:
        for i, f in enumerate(fs):
            log.write(i, f, learned_value=None if learned is None else learned[i],
                      observed_return=None if returns is None else returns[i], **kw)
    return log.path


def test_writer_records_provenance_fields(domain, tmp_path):
    critic = make_critic("sim-poor", domain, CriticMode.V, seed=0)
    res = critic.evaluate(domain.items(CriticMode.V))
    with CriticLogWriter(tmp_path / "run") as log:
        log.write_result(5, res, learned_values=[0.5] * 10, observed_returns=[None] * 9 + [1.0])
    assert log.path == tmp_path / "run" / "critic_log.jsonl"
    recs = read_critic_log(tmp_path / "run")
    assert len(recs) == 10 and set(recs[0]) == {"step", "f", "learned_value", "observed_return", "cache_hit",
                                                "parsed", "backend", "tokens_in", "tokens_out", "prompt_sha256",
                                                "template_version"}
    assert [r["f"] for r in recs] == [p.value for p in res.provenance]
    assert [r["parsed"] for r in recs] == [p.parsed for p in res.provenance]
    assert recs[0]["backend"] == "simulated:sim-poor" and recs[0]["step"] == 5
    assert recs[0]["observed_return"] is None and recs[9]["observed_return"] == 1.0
    with pytest.raises(ValueError, match="learned_values"):
        CriticLogWriter(tmp_path / "x").write_result(0, res, learned_values=[0.0])


def test_correlations_and_calibration_bins(tmp_path):
    rng = np.random.default_rng(0)
    f = rng.uniform(0, 1, 500)
    ret = 2.0 * f + 1.0  # a perfectly calibrated-up-to-affine critic
    learned = -f  # perfectly anti-correlated learner
    rep = audit_path(write_log(tmp_path / "log.jsonl", f, learned, ret, backend="simulated:sim-clean"))
    assert rep.corr_f_return_pearson == pytest.approx(1.0)
    assert rep.corr_f_return_spearman == pytest.approx(1.0)
    assert rep.corr_f_learned_pearson == pytest.approx(-1.0)
    assert len(rep.bins) == N_BINS and sum(b.count for b in rep.bins) == 500
    for b in rep.bins:
        sel = (f >= b.lo) & (f < b.hi)
        assert b.count == sel.sum()
        assert b.mean_return == pytest.approx(ret[sel].mean())


def test_bin_edges_survive_float32_values(tmp_path):
    recs = [{"f": float(np.float32(v)), "observed_return": 1.0} for v in (0.7, 0.1, 0.0, 1.0)]
    rep = audit_records(recs)
    assert [b.count for b in rep.bins] == [1, 1, 0, 0, 0, 0, 0, 1, 0, 1]


def test_missing_values_give_nan_not_errors(tmp_path):
    rep = audit_path(write_log(tmp_path / "log.jsonl", [0.2, 0.4]))
    assert rep.n_with_return == 0 and math.isnan(rep.corr_f_return_pearson)
    assert all(b.count == 0 for b in rep.bins)


def test_spearman_handles_ties():
    assert spearman(np.array([1.0, 1.0, 2.0, 3.0]), np.array([5.0, 5.0, 6.0, 7.0])) == pytest.approx(1.0)


def test_ranks_average_over_ties_by_hand():
    from vias.training.critic.audit import _ranks

    np.testing.assert_array_equal(_ranks(np.array([3.0, 1.0, 1.0, 2.0, 1.0, 7.0, 7.0])), [4, 1, 1, 3, 1, 5.5, 5.5])
    np.testing.assert_array_equal(_ranks(np.array([0.5])), [0.0])
    # Spearman's rho by its textbook formula on distinct values, 1 - 6 sum d^2 / (n (n^2 - 1))
    x, y = np.array([0.1, 0.4, 0.3, 0.9, 0.7]), np.array([1.0, 3.0, 2.0, 4.0, 6.0])
    d = np.array([0, 2, 1, 4, 3]) - np.array([0, 2, 1, 3, 4])
    assert spearman(x, y) == pytest.approx(1 - 6 * (d**2).sum() / (5 * 24))


def test_cost_and_cache_efficiency_per_backend(tmp_path):
    path = tmp_path / "critic_log.jsonl"
    with CriticLogWriter(path) as log:
        for i in range(4):
            log.write(i, 0.5, backend="openai:gpt-4o", tokens_in=1000, tokens_out=100, cache_hit=i % 2 == 0,
                      parsed=i != 3)
        log.write(4, 0.5, backend="openai:my-local-model", tokens_in=50, tokens_out=5)
    rep = audit_path(path)
    gpt = rep.per_backend["openai:gpt-4o"]
    # records 0 and 2 are cache hits: their token counts were paid for once, when first answered
    assert (gpt["tokens_in"], gpt["tokens_out"]) == (2000, 200)
    assert gpt["cost_usd"] == pytest.approx((2000 * 2.50 + 200 * 10.0) / 1e6)
    assert (gpt["records"], gpt["cache_hits"], gpt["invalid"]) == (4, 2, 1)
    assert rep.per_backend["openai:my-local-model"]["cost_known"] == 0.0
    assert rep.cache_hit_fraction == pytest.approx(2 / 5) and rep.parsed_fraction == pytest.approx(4 / 5)


def test_truncated_last_line_is_tolerated_but_corruption_is_not(tmp_path):
    path = write_log(tmp_path / "critic_log.jsonl", [0.1, 0.2], returns=[0.0, 1.0])
    with path.open("a") as fh:
        fh.write('{"step": 2, "f": 0.')  # a run killed mid-write
    assert len(read_critic_log(path)) == 2
    path.write_text('{"step": 0, "f": 0.1}\nnot json\n{"step": 1, "f": 0.2}\n')
    with pytest.raises(ValueError, match=":2:"):
        read_critic_log(path)


def test_appending_after_a_crash_keeps_the_log_readable(domain, tmp_path):
    """A resumed run appends to the log of a killed one. Appended straight after the torn last line,
    the next record was glued onto it and the whole log became unreadable (":2: not a critic log
    record"). The torn part, never a whole record, is cut off; so is a torn prompt-sidecar line."""
    from vias.training.critic import read_prompts

    critic = make_critic("sim-noisy", domain, CriticMode.V, seed=0)
    res = critic.evaluate(domain.items(CriticMode.V)[:3])
    with CriticLogWriter(tmp_path / "run") as log:
        log.write_result(0, res)
    with log.path.open("a") as fh:
        fh.write('{"step": 1, "f": 0.')  # killed mid-write
    with log.prompts_path.open("a") as fh:
        fh.write('{"prompt_sha256": "ab')
    with CriticLogWriter(tmp_path / "run") as again:  # append=True: the resumed run
        again.write_result(2, critic.evaluate(domain.items(CriticMode.V)[3:5]))
    recs = read_critic_log(tmp_path / "run")
    assert [r["step"] for r in recs] == [0, 0, 0, 2, 2]
    prompts = read_prompts(tmp_path / "run")
    assert all(r["prompt_sha256"] in prompts for r in recs)
    assert log.path.read_text().endswith("\n") and log.prompts_path.read_text().endswith("\n")
    # a file with no whole line at all is emptied, a whole one is left as it is
    torn = tmp_path / "torn" / "critic_log.jsonl"
    torn.parent.mkdir()
    torn.write_text('{"step"')
    CriticLogWriter(torn).close()
    assert torn.read_text() == ""
    whole = write_log(tmp_path / "whole.jsonl", [0.1, 0.2])
    before = whole.read_bytes()
    CriticLogWriter(whole).close()
    assert whole.read_bytes() == before


def test_audit_cli_prints_table_writes_png_and_json(tmp_path, capsys):
    rng = np.random.default_rng(1)
    f = rng.uniform(0, 1, 200)
    returns = f + rng.normal(0, 0.1, 200)
    write_log(tmp_path / "run" / "seed0", f, f + 0.1, returns, backend="simulated:sim-noisy")
    png, js = tmp_path / "cal.png", tmp_path / "audit.json"
    assert cli_main(["audit", str(tmp_path / "run"), "--plot", str(png), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "calibration" in out and "observed discounted return" in out and "200 records" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads(js.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert report["n_records"] == 200 and report["corr_f_return_pearson"] > 0.9
    assert report["corr_f_learned_pearson"] == pytest.approx(1.0)


def test_audit_cli_on_a_missing_path_is_a_clear_error(tmp_path, capsys):
    assert cli_main(["audit", str(tmp_path / "nope")]) == 2
    assert "no critic log" in capsys.readouterr().err
    (tmp_path / "ppo_run").mkdir()  # a folder with no log, e.g. a plain-PPO run: the error says why there is none
    assert cli_main(["audit", str(tmp_path / "ppo_run")]) == 2
    assert "plain PPO and TDQN do not" in capsys.readouterr().err


def test_console_script_demo_end_to_end(tmp_path):
    """The installed `vias-critic` entry point: demo writes a log, audit reads it."""
    exe = Path(sys.executable).with_name("vias-critic")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "vias.training.critic.cli"]
    env = {**os.environ, "MPLBACKEND": "Agg"}
    demo = subprocess.run([*cmd, "demo", "--spec", "sim-noisy", "--mode", "q", "--log-dir", str(tmp_path),
                           "--cache", str(tmp_path / "c.sqlite")], capture_output=True, text=True, env=env, timeout=60)
    assert demo.returncode == 0, demo.stderr
    assert "simulated:sim-noisy" in demo.stdout and "critic summary" in demo.stdout
    audit = subprocess.run([*cmd, "audit", str(tmp_path)], capture_output=True, text=True, env=env, timeout=60)
    assert audit.returncode == 0, audit.stderr
    assert "20 records" in audit.stdout


def test_audit_of_a_ppo_style_run_without_observed_returns(tmp_path, capsys):
    """A log with f and V per record but no observed return (as vias_ppo wrote before it logged the
    rollout's lambda-return, and as any writer may): the audit still reports f against V."""
    rng = np.random.default_rng(3)
    run = tmp_path / "ppo_run"
    run.mkdir()
    f = rng.uniform(0, 1, 300).astype(np.float32)
    v = 5.0 * f.astype(float) - 2.0 + rng.normal(0, 0.05, 300)  # V in return units, not in [0, 1]
    log = CriticLogWriter(run / "critic_log.jsonl", append=False)
    for i in range(300):
        log.write(64 * i, float(f[i]), learned_value=float(v[i]), cache_hit=i % 4 == 0, parsed=i % 50 != 0,
                  backend="simulated:sim-noisy", tokens_in=0, tokens_out=0)
    log.close()
    png, js = tmp_path / "cal.png", tmp_path / "audit.json"
    assert cli_main(["audit", str(run), "--plot", str(png), "--json", str(js)]) == 0
    out = capsys.readouterr().out
    assert "300 records (300 with a learned value, 0 with an observed return)" in out
    assert "no observed returns" in out and "cache hits: 25.0 %" in out and "parsed: 98.0 %" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rep = json.loads(js.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert rep["corr_f_return_pearson"] is None and rep["corr_f_learned_pearson"] > 0.99
    assert sum(b["n_learned"] for b in rep["bins"]) == 300 and sum(b["count"] for b in rep["bins"]) == 0
    for b in rep["bins"]:
        sel = (f >= b["lo"] - 1e-6) & ((f < b["hi"] - 1e-6) | (b["hi"] >= 1))
        assert b["n_records"] == b["n_learned"] == sel.sum()
        assert b["mean_learned"] == pytest.approx(v[sel].mean())
        assert b["mean_f"] == pytest.approx(f[sel].mean(), abs=1e-6)
    means = [b["mean_learned"] for b in rep["bins"]]
    assert means == sorted(means)  # f and V agree in order bin by bin
    assert rep["per_backend"]["simulated:sim-noisy"]["cost_usd"] == 0.0


def test_every_logged_value_names_a_recoverable_prompt(domain, tmp_path):
    """The exact prompt behind a logged value comes back after the run, without any cache file."""
    from vias.training.critic import TEMPLATE_VERSION, read_prompts

    critic = make_critic("sim-noisy", domain, CriticMode.Q, seed=1)  # in-memory cache only
    items = domain.items(CriticMode.Q)
    res = critic.evaluate(items)
    with CriticLogWriter(tmp_path / "run") as log:
        log.write_result(0, res)
        log.write_result(1, critic.evaluate(items))  # the same prompts again: not stored twice
        log.write(2, 0.5, prompt="a prompt of another shape")
        log.write(3, 0.5)  # no prompt given: the record simply has none
    recs = read_critic_log(tmp_path / "run")
    prompts = read_prompts(tmp_path / "run")
    assert len(prompts) == 21
    for rec, prov in zip(recs[:20], res.provenance):
        assert prompts[rec["prompt_sha256"]] == prov.prompt and rec["template_version"] == TEMPLATE_VERSION
    assert [r["prompt_sha256"] for r in recs[20:40]] == [r["prompt_sha256"] for r in recs[:20]]
    assert prompts[recs[40]["prompt_sha256"]] == "a prompt of another shape" and "prompt_sha256" not in recs[41]
    sidecar = (tmp_path / "run" / "critic_prompts.jsonl").read_text()
    assert sidecar.count("Three annotated examples") == 1  # the shared system part is stored once
    assert audit_path(tmp_path / "run").n_with_prompt == 41
    # a damaged sidecar entry is dropped, never returned as the wrong text
    lines = sidecar.splitlines()
    entry = json.loads(lines[1])
    entry["user"] = entry["user"].replace("cell", "celI")
    (tmp_path / "run" / "critic_prompts.jsonl").write_text("\n".join([lines[0], json.dumps(entry), *lines[2:]]) + "\n")
    assert entry["prompt_sha256"] not in read_prompts(tmp_path / "run") and len(read_prompts(tmp_path / "run")) == 20
    damaged = sum(1 for r in recs if r.get("prompt_sha256") == entry["prompt_sha256"])
    assert audit_path(tmp_path / "run").n_with_prompt == 41 - damaged  # the audit counts what comes back, not hashes
    (tmp_path / "run" / "critic_prompts.jsonl").unlink()
    assert audit_path(tmp_path / "run").n_with_prompt == 0  # it said 41 with the sidecar gone
