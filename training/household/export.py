"""Export a trained household TDQN policy to ONNX, with its tokenizer and action table beside it.

Files written to the export folder::

    policy.onnx      inputs  tokens int64 [B, CLAUSES, WORDS], action_mask int64 [B, n_actions] (1 = valid)
                     outputs q float32 [B, n_actions] (invalid actions = -1e9), action int64 [B]
    tokenizer.json   text -> tokens: the rule and the vocabulary (vias.training.household.tokenizer)
    actions.json     action index -> [verb, arg0, arg1] names and the action's text

The mask is applied inside the graph, so a runtime cannot forget it. ``policy.onnx`` also carries
the task, the tokenizer and the action table as metadata, so it is usable on its own.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vias.training.household.env import HouseholdEnv
from vias.training.household.world import VERBS, load_world
from vias.training.tdqn import NEG, make_tdqn


class MaskedPolicy(nn.Module):
    def __init__(self, q_net):
        super().__init__()
        self.q_net = q_net

    def forward(self, tokens: torch.Tensor, action_mask: torch.Tensor):
        q = self.q_net(tokens)
        q = torch.where(action_mask > 0, q, torch.full_like(q, NEG))
        return q, q.argmax(1)


def load_policy(run: str | Path):
    from vias.training.household.train import ArgsError  # noqa: PLC0415

    run = Path(run)
    for name in ("result.json", "model.pt"):
        if not (run / name).is_file():
            raise ArgsError(f"--run {run}: no {name} there (a finished training run folder holds model.pt and result.json)")
    try:
        res = json.loads((run / "result.json").read_text())
        res["args"]["task"], res["args"]["hidden"]
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as e:
        raise ArgsError(f"--run {run}: result.json is not a training result ({type(e).__name__}: {e})") from None
    args = res["args"]
    try:
        env = HouseholdEnv(args["task"])
    except (KeyError, ValueError, FileNotFoundError) as e:
        raise ArgsError(f"--run {run}: result.json names task {args['task']!r}, which cannot be loaded ({type(e).__name__}: {e})") from None
    q = make_tdqn(env.world, env.tokenizer, args["hidden"])
    try:
        q.load_state_dict(torch.load(run / "model.pt", weights_only=True))
    except Exception as e:  # noqa: BLE001 - torch raises UnpicklingError, RuntimeError, EOFError, ... for a bad file
        why = " ".join(str(e).split())[:300]
        raise ArgsError(f"--run {run}: model.pt is not a TDQN model of this run's task {args['task']!r} and width "
                        f"{args['hidden']} ({type(e).__name__}: {why})") from None
    q.eval()
    return q, env, res


def action_table(task: str) -> list[dict]:
    w = load_world(task)
    return [{"index": i, "verb": VERBS[v], "arg0": w.names[x], "arg1": w.names[y] if y >= 0 else None,
             "text": w.action_texts[i]} for i, (v, x, y) in enumerate(w.actions)]


def export_policy(q_net, env: HouseholdEnv, out: str | Path, meta: dict | None = None) -> Path:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    q_net.training_fast_path = False  # the dense reference path: plain gathers and sums
    policy = MaskedPolicy(q_net).eval()
    obs, _ = env.reset(seed=0)
    tokens = torch.from_numpy(np.array(obs["tokens"], np.int64))[None]
    mask = torch.from_numpy(np.array(obs["action_mask"], np.int64))[None]
    path = out / "policy.onnx"
    torch.onnx.export(policy, (tokens, mask), str(path), input_names=["tokens", "action_mask"],
                      output_names=["q", "action"], dynamic_axes={"tokens": {0: "batch"}, "action_mask": {0: "batch"},
                                                                  "q": {0: "batch"}, "action": {0: "batch"}},
                      opset_version=17, dynamo=False)
    q_net.training_fast_path = True
    tok_json = env.tokenizer.to_json()
    actions = action_table(env.task)
    (out / "tokenizer.json").write_text(tok_json)
    (out / "actions.json").write_text(json.dumps(actions, indent=1))

    import onnx  # noqa: PLC0415

    model = onnx.load(str(path))
    props = {"format": "vias-household-tdqn-v1", "task": env.task, "tokenizer": tok_json,
             "actions": json.dumps([a["text"] for a in actions]), **{k: str(v) for k, v in (meta or {}).items()}}
    for k, v in props.items():
        entry = model.metadata_props.add()
        entry.key, entry.value = k, v
    onnx.save(model, str(path))
    return path


def compare_torch_ort(q_net, env: HouseholdEnv, onnx_path: str | Path, n_obs: int = 256, seed: int = 0) -> dict:
    """Run torch and ONNX Runtime on ``n_obs`` observations from random play; max |dq| and argmax agreement."""
    import onnxruntime as ort  # noqa: PLC0415

    rng = np.random.default_rng(seed)
    toks, masks = [], []
    obs, _ = env.reset(seed=seed)
    while len(toks) < n_obs:
        toks.append(np.array(obs["tokens"], np.int64))
        masks.append(np.array(obs["action_mask"], np.int64))
        valid = np.flatnonzero(obs["action_mask"])
        obs, _, term, trunc, _ = env.step(int(valid[rng.integers(len(valid))]))
        if term or trunc:
            obs, _ = env.reset()
    tokens, mask = np.stack(toks), np.stack(masks)
    with torch.no_grad():
        q_t, a_t = MaskedPolicy(q_net).eval()(torch.from_numpy(tokens), torch.from_numpy(mask))
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    q_o, a_o = sess.run(["q", "action"], {"tokens": tokens, "action_mask": mask})
    valid = mask > 0
    return {"n_obs": n_obs, "max_abs_dq_valid": float(np.abs(q_t.numpy()[valid] - q_o[valid]).max()),
            "argmax_agreement": float((a_t.numpy() == a_o).mean())}


def export_run(run: str | Path, out: str | Path | None = None) -> dict:
    q, env, res = load_policy(run)
    out = Path(out) if out else Path(run) / "export"
    path = export_policy(q, env, out, {"agent": res["agent"], "seed": res["seed"], "critic": res["critic"]})
    check = compare_torch_ort(q, env, path)
    return {"onnx": str(path), "tokenizer": str(out / "tokenizer.json"), "actions": str(out / "actions.json"), **check}
