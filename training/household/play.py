"""Run an exported household policy (``policy.onnx`` from ``vias-household export``) in the text world.

    vias-household play --policy results/household/runs/sim-noisy/setup_table/vias/seed0/export/policy.onnx

The file is all it needs: the task, the tokenizer and the action table come from its metadata; the
episodes are the text world's, chosen by episode seed. Actions are the graph's ``action`` output,
the greedy valid action (the mask is inside the graph), so a run is deterministic: by default the
episodes are the training's 100 final-evaluation episodes, and the success rate equals the run's
``final_success_100`` when the export agrees with torch (``vias-household export`` checks that).

The policy runs through ONNX Runtime with the runtime's session options (one thread, sequential).
A file that is not a household export, was exported for another world (its action table differs
from the world's) or whose graph does not take this world's tensors is refused with one line.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FORMAT = "vias-household-tdqn-v1"


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split())[:200]


class HouseholdPolicyError(ValueError):
    """An ONNX file that cannot act in the household world, with the reason."""


@dataclass
class EpisodeLog:
    episode_seed: int
    success: bool
    steps: int
    actions: list[int]  # the chosen action indices, in order
    transcript: list[tuple[str, str]]  # (observation text, chosen action text), when recorded


class HouseholdOnnxPolicy:
    """The exported TDQN: ``act(tokens, action_mask) -> action index``."""

    def __init__(self, path: str | Path) -> None:
        import onnxruntime as ort  # noqa: PLC0415

        from vias.runtime.policy import _session_options  # noqa: PLC0415
        from vias.training.household.env import HouseholdEnv  # noqa: PLC0415
        from vias.training.household.tokenizer import Tokenizer  # noqa: PLC0415
        from vias.training.household.world import TASKS  # noqa: PLC0415

        self.path = Path(path)
        if not self.path.is_file():
            raise HouseholdPolicyError(f"{self.path}: no such file (vias-household export --run RUN writes RUN/export/policy.onnx)")
        try:
            self.session = ort.InferenceSession(str(self.path), _session_options(), providers=["CPUExecutionProvider"])
        except Exception as e:  # noqa: BLE001 - ORT raises its own Fail / InvalidProtobuf / ... for a bad file
            raise HouseholdPolicyError(f"{self.path}: not an ONNX model ONNX Runtime can load ({_one_line(e)})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if meta.get("format") != FORMAT:
            raise HouseholdPolicyError(f"{self.path}: metadata format is {meta.get('format')!r}, not {FORMAT!r} "
                                       "(a file written by vias-household export)")
        self.meta = meta
        # export writes every metadata value with str(), so a run without a critic (TDQN) says "None"
        self.critic = meta.get("critic") if meta.get("critic") not in (None, "", "None") else None
        self.task = meta.get("task", "")
        if self.task not in TASKS:
            raise HouseholdPolicyError(f"{self.path}: task {self.task!r} is not one of {', '.join(TASKS)}")
        try:
            tokenizer = Tokenizer.from_json(meta["tokenizer"])
            actions = json.loads(meta["actions"])
        except (KeyError, json.JSONDecodeError, TypeError) as e:
            raise HouseholdPolicyError(f"{self.path}: metadata tokenizer or actions unreadable ({type(e).__name__}: {e})") from None
        self.env = HouseholdEnv(self.task, tokenizer=tokenizer)
        world_actions = list(self.env.world.action_texts)
        if actions != world_actions:
            differ = next((i for i, (a, b) in enumerate(zip(actions, world_actions)) if a != b), min(len(actions), len(world_actions)))
            raise HouseholdPolicyError(f"{self.path}: its action table ({len(actions)} actions) is not this {self.task} world's "
                                       f"({len(world_actions)}); first difference at index {differ}: the file was exported for another world")
        inputs = {i.name for i in self.session.get_inputs()}
        outputs = {o.name for o in self.session.get_outputs()}
        if inputs != {"tokens", "action_mask"} or "action" not in outputs:
            raise HouseholdPolicyError(f"{self.path}: inputs {sorted(inputs)} and outputs {sorted(outputs)}; "
                                       "expected inputs tokens, action_mask and an output action")
        # a probe on the start of one episode: the graph must take this world's tensors and answer a valid action
        obs, _ = self.env.reset(options={"episode_seed": 0})
        try:
            a = self.act(obs["tokens"], obs["action_mask"])
        except Exception as e:  # noqa: BLE001 - ORT's shape / type errors
            raise HouseholdPolicyError(f"{self.path}: the graph does not run on this world's observation "
                                       f"({_one_line(e)})") from None
        if not obs["action_mask"][a]:
            raise HouseholdPolicyError(f"{self.path}: the graph chose action {a}, which is not valid in the probe state")

    def act(self, tokens: np.ndarray, action_mask: np.ndarray) -> int:
        out = self.session.run(["action"], {"tokens": np.asarray(tokens, np.int64)[None], "action_mask": np.asarray(action_mask, np.int64)[None]})
        return int(out[0][0])


def play(policy: HouseholdOnnxPolicy, episodes: int, seed_base: int, record: int = 0, progress=None) -> dict:
    """``episodes`` greedy episodes with episode seeds ``seed_base``, ``seed_base + 1``, ...; the
    first ``record`` keep their transcripts."""
    env = policy.env
    logs = []
    for i in range(episodes):
        obs, info = env.reset(options={"episode_seed": seed_base + i})
        text, transcript, actions, success = info["text"], [], [], False
        for t in range(1, env.world.step_limit + 1):
            a = policy.act(obs["tokens"], obs["action_mask"])
            actions.append(a)
            if i < record:
                transcript.append((text, env.world.action_texts[a]))
            obs, _, success, trunc, info = env.step(a)
            text = info["text"]
            if success or trunc:
                break
        logs.append(EpisodeLog(seed_base + i, bool(success), t, actions, transcript))
        if progress is not None:
            progress(i + 1, episodes)
    wins = sum(lg.success for lg in logs)
    return {"policy": str(policy.path), "task": policy.task, "agent": policy.meta.get("agent"), "seed": policy.meta.get("seed"),
            "critic": policy.critic, "episodes": episodes, "seed_base": seed_base, "successes": wins,
            "success_rate": wins / episodes, "mean_steps": float(np.mean([lg.steps for lg in logs])),
            "mean_steps_success": float(np.mean([lg.steps for lg in logs if lg.success])) if wins else None,
            "logs": logs}
