"""Export a Stable-Baselines3 PPO policy to a self-contained ONNX file.

The graph computes ``clip(mu(clip((obs - mean) / sqrt(var + eps), -c, c)), -1, 1)``: the
VecNormalize statistics and both clips are inside it (Isaac Lab's exporter does the same), so the
runtime feeds raw observations and cannot forget the pre/post-processing (SB3's export guide warns
about exactly that trap). The action is the Gaussian mean: the deterministic policy.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch
from torch import nn

from .files import replacing


class ExportablePolicy(nn.Module):
    def __init__(self, policy, obs_mean: np.ndarray, obs_var: np.ndarray, clip_obs: float, eps: float = 1e-8) -> None:
        super().__init__()
        self.features = policy.features_extractor
        self.actor = policy.mlp_extractor.policy_net
        self.action_net = policy.action_net
        self.register_buffer("obs_mean", torch.as_tensor(obs_mean, dtype=torch.float32))
        self.register_buffer("obs_std", torch.sqrt(torch.as_tensor(obs_var, dtype=torch.float32) + eps))
        self.clip_obs = float(clip_obs)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = torch.clamp((obs - self.obs_mean) / self.obs_std, -self.clip_obs, self.clip_obs)
        return torch.clamp(self.action_net(self.actor(self.features(x))), -1.0, 1.0)


def export_ppo(model, vecnorm, path: str | Path, metadata: dict[str, object]) -> Path:
    """Write ``path`` (.onnx) with ``metadata`` (values JSON-encoded unless str) as metadata_props.

    The file is built beside ``path`` and renamed over it when complete, so a reader (the runtime,
    a running training's Put env) sees the old file or the whole new one, never a half-written one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as tmp:
        _write_onnx(model, vecnorm, tmp, metadata)
    return path


def _write_onnx(model, vecnorm, path: Path, metadata: dict[str, object]) -> None:
    space = model.action_space  # the graph clips actions to [-1, 1], SB3's predict clips to the Box
    if not (np.all(np.asarray(space.low) == -1.0) and np.all(np.asarray(space.high) == 1.0)):
        raise ValueError(f"export clips actions to [-1, 1], but the action space is [{space.low}, {space.high}]; "
                         "the exported file would act unlike the trained policy")
    if vecnorm is not None and vecnorm.norm_obs:
        mean, var, clip = vecnorm.obs_rms.mean, vecnorm.obs_rms.var, vecnorm.clip_obs
        eps = vecnorm.epsilon
    else:
        n = model.observation_space.shape[0]
        mean, var, clip, eps = np.zeros(n), np.ones(n) - 1e-8, np.inf, 1e-8
    module = ExportablePolicy(model.policy, mean, var, clip, eps).eval()
    dummy = torch.zeros(1, model.observation_space.shape[0], dtype=torch.float32)
    with warnings.catch_warnings():
        # the TorchScript exporter is deprecated, but the dynamo one needs onnxscript; this small
        # MLP exports identically with either, and the torch-vs-ORT test guards the result
        warnings.simplefilter("ignore", DeprecationWarning)
        _export(module, dummy, path)
    m = onnx.load(str(path))
    del m.metadata_props[:]
    for k, v in metadata.items():
        entry = m.metadata_props.add()
        entry.key, entry.value = k, v if isinstance(v, str) else json.dumps(v)
    onnx.checker.check_model(m)
    onnx.save(m, str(path))


def _export(module: nn.Module, dummy: torch.Tensor, path: Path) -> None:
    torch.onnx.export(
        module,
        (dummy,),
        str(path),
        input_names=["obs"],
        output_names=["actions"],
        dynamic_axes={"obs": {0: "batch"}, "actions": {0: "batch"}},
        opset_version=17,
        dynamo=False,
    )


def torch_actions(model, vecnorm, obs: np.ndarray) -> np.ndarray:
    """Reference: the same deterministic action computed in torch eager from the SB3 objects."""
    o = vecnorm.normalize_obs(obs) if vecnorm is not None else obs
    with torch.no_grad():
        act, _, _ = model.policy(torch.as_tensor(o, dtype=torch.float32), deterministic=True)
    return np.clip(act.numpy(), -1.0, 1.0)
