"""The policy seam: self-contained ONNX files run with ONNX Runtime.

Contract
--------
- input ``obs``: float32 ``[1, N]`` (the batch dimension may be symbolic);
- output ``actions``: float32 ``[1, A]``;
- normalisation and clipping are inside the graph (the runtime feeds raw observations);
- metadata (``onnx`` ``metadata_props``) records the layout and semantics; see ``REQUIRED_METADATA``.

Loading validates the file against what the caller expects and refuses a mismatch with a reason.
Sessions use one intra-op and one inter-op thread and sequential execution, so results are
deterministic run to run on the same machine.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

def _layout_size(k) -> int:
    """A slice size from ``vias.obs_layout``: a whole number > 0 as JSON wrote it. int() would round
    3.9 down to 3 and let a file whose layout is not the runtime's pass the layout check."""
    if isinstance(k, bool) or not isinstance(k, int) or k <= 0:
        raise ValueError(f"a slice size must be a whole number > 0, got {k!r}")
    return k


# The action scale (controller.action_scale) of a file whose metadata has no ``vias.action_scale``:
# training's envs ran on the ned_sim profile, and these are its values since 30c8ca4 (13 Dec; the
# first commit had ee_step 0.01 and gripper_speed 0.1). Every shipped file was trained with them:
# tests/test_shipped_policies.py replays each file's recorded training-time evaluation (to its digits) under
# these values, which another step or rate would not reproduce.
LEGACY_ACTION_SCALE = {"ee_step_m": 0.015, "ctrl_dt_s": 0.04, "gripper_speed_mps": 0.2}
REQUIRED_METADATA = ("vias.task", "vias.obs_layout", "vias.obs_dim", "vias.action_dim", "vias.action_semantics")


class PolicyError(ValueError):
    """A policy file is missing or does not match what the runtime expects."""


class Policy(Protocol):
    task: str

    def __call__(self, obs: np.ndarray) -> np.ndarray: ...


@dataclass(frozen=True)
class PolicySpec:
    """What the caller expects; compared with the file's metadata at load time."""

    task: str
    obs_layout: tuple[tuple[str, int], ...]
    action_dim: int
    action_semantics: str
    action_scale: dict[str, float] | None = None  # the running profile's (controller.action_scale); None: not checked


def _session_options():
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    return so


class OnnxPolicy:
    def __init__(self, path: str | Path, expect: PolicySpec | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.exists():
            raise PolicyError(f"{self.path}: policy file not found")
        try:
            self.session = ort.InferenceSession(str(self.path), sess_options=_session_options(), providers=["CPUExecutionProvider"])
        except Exception as e:  # ORT raises several types for a bad file
            raise PolicyError(f"{self.path}: not a loadable ONNX model ({type(e).__name__}: {str(e).splitlines()[0]})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        self.metadata = dict(meta)
        missing = [k for k in REQUIRED_METADATA if k not in meta]
        if missing:
            raise PolicyError(f"{self.path}: missing metadata {', '.join(missing)}")
        self.task = meta["vias.task"]
        try:
            self.obs_layout = tuple((str(n), _layout_size(k)) for n, k in json.loads(meta["vias.obs_layout"]))
            self.obs_dim = int(meta["vias.obs_dim"])
            self.action_dim = int(meta["vias.action_dim"])
        except (ValueError, TypeError) as e:  # json.JSONDecodeError is a ValueError
            raise PolicyError(f"{self.path}: malformed metadata (obs_layout must be a JSON list of [name, size], "
                              f"obs_dim and action_dim integers): {type(e).__name__}: {e}") from None
        self.action_semantics = meta["vias.action_semantics"]
        # Files exported before the key existed (the shipped ones among them) were trained in envs on
        # ned_sim: LEGACY_ACTION_SCALE, see there.
        self.action_scale: dict[str, float] = dict(LEGACY_ACTION_SCALE)
        if "vias.action_scale" in meta:
            try:
                scale = json.loads(meta["vias.action_scale"])
                self.action_scale = {str(k): float(v) for k, v in scale.items()}
            except (ValueError, TypeError, AttributeError) as e:
                raise PolicyError(f"{self.path}: malformed metadata vias.action_scale (a JSON object of numbers): "
                                  f"{type(e).__name__}: {e}") from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if [i.name for i in inputs] != ["obs"]:
            raise PolicyError(f"{self.path}: expected one input named 'obs', got {[i.name for i in inputs]}")
        if "actions" not in [o.name for o in outputs]:
            raise PolicyError(f"{self.path}: expected an output named 'actions', got {[o.name for o in outputs]}")
        inp = inputs[0]
        if inp.type != "tensor(float)":
            raise PolicyError(f"{self.path}: input 'obs' must be float32, got {inp.type}")
        if len(inp.shape) != 2 or (isinstance(inp.shape[1], int) and inp.shape[1] != self.obs_dim):
            raise PolicyError(f"{self.path}: input 'obs' shape {inp.shape} does not match obs_dim {self.obs_dim}")
        if sum(k for _, k in self.obs_layout) != self.obs_dim:
            raise PolicyError(f"{self.path}: obs_layout sums to {sum(k for _, k in self.obs_layout)}, not obs_dim {self.obs_dim}")
        if expect is not None:
            self.check(expect)
        out = next(o for o in outputs if o.name == "actions")
        if out.type != "tensor(float)":
            raise PolicyError(f"{self.path}: output 'actions' must be float32, got {out.type}")
        if len(out.shape) != 2 or (isinstance(out.shape[1], int) and out.shape[1] != self.action_dim):
            raise PolicyError(f"{self.path}: output 'actions' shape {out.shape} does not match action_dim {self.action_dim}")
        if isinstance(inp.shape[0], int) and inp.shape[0] != 1:
            raise PolicyError(f"{self.path}: input 'obs' has a fixed batch of {inp.shape[0]}; the runtime feeds one observation "
                              f"at a time, [1, {self.obs_dim}]")
        self._probe()
        # the hot path runs through an I/O binding to two fixed buffers: no per-call input dict,
        # name lookup or output allocation (the same graph and kernels as session.run). The probe
        # has shown the answer to one observation is (1, action_dim), symbolic width or not
        self._buf = np.zeros((1, self.obs_dim), dtype=np.float32)
        self._out = np.zeros((1, self.action_dim), dtype=np.float32)
        self._binding = self.session.io_binding()
        self._binding.bind_cpu_input("obs", self._buf)
        self._binding.bind_output("actions", "cpu", 0, np.float32, list(self._out.shape), self._out.ctypes.data)

    def _probe(self) -> None:
        """One call on an all-zero observation at load. The declared shapes leave things open (a
        symbolic width; a declared output width the graph does not compute, which ONNX Runtime then
        reports as unknown); without this such a file loaded and failed on its first tick, or gave
        every tick a mis-shaped action to hold on."""
        try:
            got = self.session.run(["actions"], {"obs": np.zeros((1, self.obs_dim), np.float32)})[0]
        except Exception as e:  # ORT raises several types for a graph that cannot run on this input
            raise PolicyError(f"{self.path}: the graph does not run on one observation of shape [1, {self.obs_dim}] "
                              f"({type(e).__name__}: {str(e).splitlines()[0]})") from None
        if got.dtype != np.float32 or got.shape != (1, self.action_dim):
            raise PolicyError(f"{self.path}: output 'actions' for one observation is {got.dtype} {got.shape}, "
                              f"expected float32 (1, {self.action_dim})")
        if not np.all(np.isfinite(got)):
            raise PolicyError(f"{self.path}: output 'actions' is not finite for an all-zero observation: {got[0].tolist()}")

    def check(self, expect: PolicySpec) -> None:
        if self.task != expect.task:
            raise PolicyError(f"{self.path}: policy is for task '{self.task}', expected '{expect.task}'")
        if self.obs_layout != tuple(expect.obs_layout):
            raise PolicyError(f"{self.path}: observation layout {list(self.obs_layout)} does not match the runtime's {list(expect.obs_layout)}")
        if self.action_dim != expect.action_dim:
            raise PolicyError(f"{self.path}: action_dim {self.action_dim}, expected {expect.action_dim}")
        if self.action_semantics != expect.action_semantics:
            raise PolicyError(f"{self.path}: action semantics '{self.action_semantics}' differ from the runtime's '{expect.action_semantics}'")
        if expect.action_scale is not None:
            diff = [f"{k} {self.action_scale.get(k)} (profile: {v:g})" for k, v in expect.action_scale.items()
                    if self.action_scale.get(k) is None or not math.isclose(self.action_scale[k], v, rel_tol=1e-9)]
            if diff:
                raise PolicyError(f"{self.path}: trained with another action scale than the profile gives, so its actions "
                                  f"would mean other motions: {', '.join(diff)}; run it with the training's values or retrain")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        if np.shape(obs) != self._buf.shape[1:]:  # assigning would broadcast a scalar or [1] to every input
            raise PolicyError(f"{self.path}: observation of shape {np.shape(obs)}, expected ({self.obs_dim},)")
        self._buf[0] = obs
        self.session.run_with_iobinding(self._binding)
        return self._out[0].copy()
