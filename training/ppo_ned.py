"""Train PPO (Stable-Baselines3) on a Ned2 skill and export a self-contained ONNX policy.

    vias-train-ppo --task grab --total-timesteps 300000 --seed 0

Reads top to bottom: arguments, seeding, environments, the learner, training with periodic
evaluation (CSV), export to ONNX with normalisation inside, evaluation of the exported file through
the same environment (this is the success rate recorded in the file's metadata).
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import tyro
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from vias.runtime.config import REPO_ROOT, ProfileError, load_profile
from vias.runtime.controller import ACTION_DIM, ACTION_SEMANTICS, action_scale
from vias.runtime.tasks import ENV_IDS, OBS_DIM, OBS_LAYOUT
from vias.runtime.tasks.env import NedSkillEnv, grab_policy_path

from .export import export_ppo
from .files import replacing, usage_error, write_json_atomic, write_text_atomic


@dataclass
class Args:
    task: Literal["grab", "put"] = "grab"
    """skill to learn"""
    total_timesteps: int = 300_000
    """environment steps (ticks at 25 Hz) over all parallel envs"""
    seed: int = 0
    """seeds torch, numpy, the env resets and PPO's sampling"""
    n_envs: int = 4
    """environments stepped in lock-step in one process (DummyVecEnv: deterministic)"""
    n_steps: int = 256
    """rollout length per env per update"""
    batch_size: int = 256
    n_epochs: int = 10
    learning_rate: float = 3e-4
    gamma: float = 0.98
    gae_lambda: float = 0.95
    ent_coef: float = 0.0
    net_arch: tuple[int, ...] = (64, 64)
    log_std_init: float = 0.0
    """initial log std of the Gaussian policy"""
    max_ticks: int = 100
    """episode length in training [ticks]"""
    put_start: Literal["synthetic", "after_grab", "after_policy_grab"] = "synthetic"
    """Put only: where episodes start. "synthetic" samples a held block; "after_grab" runs a scripted Grab
    first; "after_policy_grab" runs the Grab ONNX policy first (--grab-policy), as the runtime chains them"""
    grab_policy: str = ""
    """Put with after_policy_grab: the Grab ONNX file (default: the ned_sim profile's policy.grab)"""
    reward: Literal["dense", "sparse"] = "dense"
    """"dense": the task's shaped reward; "sparse": success bonus (and Put's drop penalty) only"""
    profile: str = "ned_sim"
    """the hardware profile (name in hw_profiles/ or a .toml path) whose MuJoCo twin the envs run: its
    model, rates, limits and backend options, e.g. ned_sim_bus_latency to train with readings one
    control period late, as on a CAN bus; the evaluations use it too"""
    layout: Literal["random", "fixed"] = "random"
    """where the block and the placement point are: drawn every episode ("random", as in the runtime and
    every shipped policy), or fixed at their regions' centres ("fixed", the seed paper's set-up); the
    evaluations use the same layout"""
    norm_reward: bool = True
    """VecNormalize reward scaling (off for sparse rewards: a return std of ~0 before the first success
    makes the scale meaningless)"""
    eval_every: int = 10_000
    """evaluate the deterministic policy every N env steps (0: never)"""
    eval_episodes: int = 10
    final_eval_episodes: int = 50
    """episodes for the exported file's success rate (seeds 10_000 + i)"""
    out: str = ""
    """ONNX path; default <run_dir>/<task>_ppo.onnx (vias-train-vias-ppo: <task>_vias_ppo.onnx). A shipped
    file is replaced only when named here (e.g. models/policies/grab_vias_ppo.onnx, as tools/train_policies.sh does)"""
    run_dir: str = ""
    """where curves and the SB3 checkpoint go; default runs/train/<task>_ppo_seed<seed> (VIAS: <task>_vias_ppo_seed<seed>)"""
    export: bool = True
    progress: bool = True


class EvalCurve(BaseCallback):
    """Two learning curves, one CSV row per point.

    - ``curve.csv``: every ``eval_every`` env steps, the deterministic policy on ``eval_episodes``
      seeded episodes of a separate env (costs extra env steps; noisy with few episodes).
    - ``train_curve.csv``: at every rollout end (``n_steps * n_envs`` steps), the mean accumulated
      reward of the training episodes that finished during that rollout (the stochastic policy, as
      SB3 reports ``ep_rew_mean``, but without its 100-episode lag). Free, and averaged over ~10
      episodes per point; Fig 2 uses this one.
    """

    def __init__(self, args: Args, csv_path: Path) -> None:
        super().__init__()
        self.args, self.csv_path = args, csv_path
        self.train_csv_path = csv_path.with_name("train_curve.csv")
        self.next_eval = 0
        self.rows: list[dict] = []
        self.train_rows: list[dict] = []
        self._returns: list[float] = []
        self._successes: list[float] = []

    def _on_rollout_end(self) -> None:
        if not self._returns:
            return
        self.train_rows.append({"timesteps": self.num_timesteps, "mean_return": float(np.mean(self._returns)),
                                "success_rate": float(np.mean(self._successes)), "episodes": len(self._returns)})
        self._returns.clear()
        self._successes.clear()
        write_csv(self.train_csv_path, self.train_rows)

    def _on_step(self) -> bool:
        for info, done in zip(self.locals["infos"], self.locals["dones"]):
            if done and "episode" in info:  # Monitor's summary of the finished episode (raw env reward)
                self._returns.append(float(info["episode"]["r"]))
                self._successes.append(float(info.get("success", False)))
        if self.args.eval_every and self.num_timesteps >= self.next_eval:
            self._evaluate()
        return True

    def _on_training_start(self) -> None:
        # the untrained policy at step 0 (it was evaluated at the first step and logged as step
        # n_envs, though no update had happened)
        if self.args.eval_every:
            self._evaluate()

    def _evaluate(self) -> None:
        self.next_eval += self.args.eval_every
        vec = self.model.get_env()
        ret, succ = evaluate(lambda o: self.model.predict(vec.normalize_obs(o), deterministic=True)[0], self.args, self.args.eval_episodes, seed0=50_000)
        row = {"timesteps": self.num_timesteps, "mean_return": ret, "success_rate": succ}
        self.rows.append(row)
        write_csv(self.csv_path, self.rows)
        if self.args.progress:
            print(f"[{self.args.task}] step {self.num_timesteps:>8d}  return {ret:8.2f}  success {succ:.2f}", flush=True)


def write_csv(path: Path, rows: list[dict]) -> None:
    """Rewritten at every curve point, so written atomically: an interrupt leaves the last whole file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    write_text_atomic(path, buf.getvalue(), newline="")


def evaluate(act, args: Args, episodes: int, seed0: int) -> tuple[float, float]:
    """Mean episode return and success rate of ``act(obs) -> action`` over seeded episodes."""
    env = NedSkillEnv(args.task, max_ticks=args.max_ticks, **env_options(args))
    returns, successes = [], []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed0 + i)
        total, done, info = 0.0, False, {"success": False}
        while not done:
            obs, r, term, trunc, info = env.step(act(obs))
            total += r
            done = term or trunc
        returns.append(total)
        successes.append(float(info["success"]))
    env.close()
    return float(np.mean(returns)), float(np.mean(successes))


def put_start_text(args: Args) -> str:
    """Where Put's episodes started, for the file's metadata (the Grab file by name and content hash)."""
    if args.task != "put" or args.put_start == "synthetic":
        return ""
    if args.put_start == "after_grab":
        return ", Put starts after a scripted Grab"
    path = grab_policy_path(load_profile(args.profile), args.grab_policy or None)  # the envs' profile
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()[:12]
    return f", Put starts after an episode of the Grab policy {Path(path).name} (sha256 {digest})"


def train_profile_text(profile) -> str:
    """The training profile as a file's metadata names it: its name and the sha256 of its file
    (the file itself, its ``extends`` chain not included)."""
    digest = hashlib.sha256(Path(profile.path).read_bytes()).hexdigest()[:12] if profile.path else "no file"
    return f"{profile.name} ({Path(profile.path).name if profile.path else 'built in'}, sha256 {digest})"


def default_run_dir(args: Args, algo_name: str) -> Path:
    """runs/train/<task>_<algo>[_<profile>][_fixed]_seed<seed>: a run on another profile or layout
    does not land in (and replace) the default run's folder."""
    tags = ([Path(args.profile).stem] if args.profile != "ned_sim" else []) + (["fixed"] if args.layout == "fixed" else [])
    return REPO_ROOT / "runs" / "train" / "_".join([args.task, algo_name, *tags, f"seed{args.seed}"])


def env_options(args: Args) -> dict:
    return {"profile": args.profile, "put_start": args.put_start, "grab_policy": args.grab_policy or None, "reward": args.reward,
            "layout": args.layout}


def make_env(args: Args):
    return make_vec_env(NedSkillEnv, n_envs=args.n_envs, seed=args.seed, vec_env_cls=DummyVecEnv,
                        env_kwargs={"task": args.task, "max_ticks": args.max_ticks, **env_options(args)})


def build_ppo(args: Args, venv, algo_cls=PPO, **extra) -> PPO:
    return algo_cls(
        "MlpPolicy",
        venv,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        learning_rate=args.learning_rate,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        ent_coef=args.ent_coef,
        policy_kwargs={"net_arch": list(args.net_arch), "log_std_init": args.log_std_init},
        seed=args.seed,
        device="cpu",
        verbose=0,
        **extra,
    )


def command_line() -> str:
    """How this process was started, with a console script named by its name rather than its path,
    and a ``python -m module`` launch as that (its argv[0] is the module's file, which cannot be run
    as a script: the package's relative imports fail)."""
    prog = Path(sys.argv[0]).name
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    if prog.startswith("vias-"):
        head = prog
    elif spec is not None and spec.name:
        module = spec.name.removesuffix(".__main__")
        head = shlex.join([Path(sys.executable).name, "-m", module])
    else:
        head = shlex.join([Path(sys.executable).name, *sys.argv[:1]])
    return " ".join([head, *(shlex.quote(a) for a in sys.argv[1:])])


CODE_PATHS = ("runtime", "training", "hw_profiles", "models", ":(exclude)models/policies", ":(exclude)training/results",
              ":(exclude)training/household/results", "pyproject.toml", "setup.py")
"""What a trained network depends on. Not models/policies/: the shipped files, which a training
can be told to replace (and a Put trained from a Grab file records that file by hash). Not the
results folders: a run written there (``--out training/results/<new>``) is an output, and marked
every later run "+changes"."""


def platform_text() -> str:
    """The machine a training ran on, as far as its numbers depend on it: CPU model and torch's CPU
    kernel level. The same code and seed gave another network on another VM of this project's
    machine type (17 Dec: a different first rollout), so training is deterministic per machine,
    and a result records which."""
    import platform

    cpu = "unknown CPU"
    try:
        info = Path("/proc/cpuinfo").read_text()
        fields = {k.strip(): v.strip() for k, _, v in (line.partition(":") for line in info.splitlines()[:30]) if v}
        cpu = f"{fields.get('model name', cpu)} (family {fields.get('cpu family', '?')}, model {fields.get('model', '?')})"
    except OSError:
        cpu = platform.processor() or cpu
    return f"{cpu}, torch {torch.__version__} CPU capability {torch.backends.cpu.get_cpu_capability()}"


def code_version() -> str:
    """Which code a run was made with: the checkout's commit, with "+changes" when a file under
    ``CODE_PATHS`` differs from it or is new there. ``VIAS_CODE_VERSION`` overrides it (a run from an
    exported copy of the tree, which has no git history); "unknown" when neither says. Training is deterministic per seed for
    one code version only: a change elsewhere (IK, tasks, physics) can give another network."""
    if os.environ.get("VIAS_CODE_VERSION"):
        return os.environ["VIAS_CODE_VERSION"]

    def git(*a: str) -> str:
        return subprocess.run(["git", "-C", str(REPO_ROOT), *a], capture_output=True, text=True, timeout=20, check=True).stdout.strip()

    try:
        head = git("rev-parse", "--short=12", "HEAD")
        return head + ("+changes" if git("status", "--porcelain", "--", *CODE_PATHS) else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def seed_everything(seed: int) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)


def train(args: Args, algo_cls=PPO, algo_name: str = "ppo", extra_metadata: dict | None = None, callbacks=(), **algo_kwargs) -> dict:
    """Train, export and evaluate. ``callbacks`` (SB3 callbacks) are how VIAS plugs in its shaping."""
    seed_everything(args.seed)
    version = code_version()  # the code as training starts (HEAD may move during a long run)
    run_dir = Path(args.run_dir or default_run_dir(args, algo_name))
    # into the run folder unless named: a bare training command must not replace a shipped policy
    # (the ned_sim default the demo and the shipped-policy tests run)
    out = Path(args.out or run_dir / f"{args.task}_{algo_name}.onnx")
    put_start = put_start_text(args)  # hashes the Grab file the envs load now, not the file there at the end
    venv = VecNormalize(make_env(args), norm_obs=True, norm_reward=args.norm_reward, clip_obs=10.0, gamma=args.gamma)
    model = build_ppo(args, venv, algo_cls, **algo_kwargs)
    curve = EvalCurve(args, run_dir / "curve.csv")
    t0 = time.perf_counter()
    model.learn(total_timesteps=args.total_timesteps, callback=CallbackList([*callbacks, curve]), progress_bar=False)
    train_s = time.perf_counter() - t0
    run_dir.mkdir(parents=True, exist_ok=True)
    # written beside and renamed over, so an interrupt leaves an earlier run's files whole, not cut off
    with replacing(run_dir / "model.zip", "model.tmp.zip") as tmp:
        model.save(tmp)
    with replacing(run_dir / "vecnormalize.pkl") as tmp:
        venv.save(str(tmp))
    # SB3 finishes whole rollouts (n_steps * n_envs), so the steps run can exceed the budget asked for
    result = {"task": args.task, "algo": algo_name, "seed": args.seed, "timesteps": args.total_timesteps,
              "timesteps_run": int(model.num_timesteps), "train_seconds": round(train_s, 1),
              "run_dir": str(run_dir), "code_version": version, "platform": platform_text()}
    if args.export:
        from vias.runtime.policy import OnnxPolicy

        command = command_line()
        env_profile = venv.get_attr("profile", indices=[0])[0]  # the profile the envs ran
        meta = {
            "vias.task": args.task,
            "vias.obs_layout": [list(x) for x in OBS_LAYOUT],
            "vias.obs_dim": str(OBS_DIM),
            "vias.action_dim": str(ACTION_DIM),
            "vias.action_semantics": ACTION_SEMANTICS,
            "vias.action_scale": action_scale(env_profile),
            "vias.env_id": ENV_IDS[args.task],
            # the twin it was trained on (the runtime checks the action scale above, not the scene,
            # limits or rates, so this says which profile's those were)
            "vias.train_profile": train_profile_text(env_profile),
            "vias.algo": algo_name,
            "vias.command": command,
            "vias.code_version": version,
            "vias.platform": result["platform"],
            "vias.seed": str(args.seed),
            "vias.total_timesteps": str(args.total_timesteps),
            "vias.timesteps_run": str(model.num_timesteps),
            "vias.args": asdict(args),
            **(extra_metadata or {}),
        }
        # The file is evaluated before it goes to ``out``: staged in the run folder, so an interrupted
        # or failed evaluation leaves the previous ``out`` (a shipped policy) as it was, never a new
        # file without its evaluation metadata.
        staged = export_ppo(model, venv, run_dir / "policy_unevaluated.onnx", meta)
        policy = OnnxPolicy(staged)
        ret, succ = evaluate(policy, args, args.final_eval_episodes, seed0=10_000)
        meta["vias.eval_success_rate"] = f"{succ:.3f}"
        meta["vias.eval_mean_return"] = f"{ret:.3f}"
        episodes = "randomized episodes" if args.layout == "random" else "episodes with the block and placement point fixed at their regions' centres"
        meta["vias.eval_protocol"] = (f"{args.final_eval_episodes} {episodes}, seeds 10000..{10000 + args.final_eval_episodes - 1}, "
                                      f"exported ONNX policy, max_ticks {args.max_ticks}" + put_start
                                      + (f", profile {args.profile}" if args.profile != "ned_sim" else ""))
        export_ppo(model, venv, out, meta)
        staged.unlink(missing_ok=True)
        result.update({"onnx": str(out), "eval_success_rate": succ, "eval_mean_return": ret})
    write_json_atomic(run_dir / "result.json", result)
    print(json.dumps(result, indent=2))
    return result


def ppo_args_problem(a: Args) -> str | None:
    """Why these settings cannot train, or None; checked before any run folder is made, so a bad
    value is one line at the start, not a traceback from SB3 or the env (shared by
    vias-train-ppo and vias-train-vias-ppo)."""
    for flag, value in (("--total-timesteps", a.total_timesteps), ("--n-envs", a.n_envs), ("--n-steps", a.n_steps),
                        ("--batch-size", a.batch_size), ("--n-epochs", a.n_epochs), ("--max-ticks", a.max_ticks)):
        if value < 1:
            return f"{flag} must be >= 1, got {value}"
    if not 0 <= a.seed < 2**32:
        return f"--seed must be in 0 .. 2**32 - 1 (numpy's seed range), got {a.seed}"
    if a.out and Path(a.out).is_dir():  # found now, not after hours of training when the file is written
        return f"--out {a.out} is a folder; name the ONNX file to write, e.g. {Path(a.out) / (a.task + '_ppo.onnx')}"
    if a.out and any(p.exists() and not p.is_dir() for p in Path(a.out).parents):
        return f"--out {a.out}: a part of its folder path is a file"
    if a.eval_every < 0:
        return f"--eval-every must be >= 0 (0: no evaluation curve), got {a.eval_every}"
    if a.eval_every > 0 and a.eval_episodes < 1:
        return f"--eval-episodes must be >= 1 with --eval-every > 0, got {a.eval_episodes}"
    if a.export and a.final_eval_episodes < 1:
        return f"--final-eval-episodes must be >= 1 (the exported file's success rate), got {a.final_eval_episodes}"
    try:
        profile = load_profile(a.profile)
    except ProfileError as e:  # unknown name, unreadable file, or a profile that does not validate
        return f"--profile: {e}"
    if profile.backend.type != "mujoco":
        return f"--profile {a.profile}: training runs on the MuJoCo twin, and this profile's backend is {profile.backend.type!r}"
    from vias.runtime.backends.mujoco_twin import MujocoTwin  # noqa: PLC0415

    try:
        MujocoTwin(profile)  # [backend.options] are the twin's to check (a typo, a negative delay); no model is loaded
    except ProfileError as e:
        return f"--profile: {e}"
    uses_grab = a.task == "put" and a.put_start == "after_policy_grab"
    if a.grab_policy and not uses_grab:
        return "--grab-policy is read only by --task put --put-start after_policy_grab"
    if uses_grab:
        path = grab_policy_path(profile, a.grab_policy or None)
        if not Path(path).is_file():
            return f"--put-start after_policy_grab needs the Grab policy file, and {path} is not one (--grab-policy FILE)"
    return None


def main() -> None:
    args = tyro.cli(Args)
    if problem := ppo_args_problem(args):  # before any run folder is made
        usage_error("vias-train-ppo", problem)
    train(args)


if __name__ == "__main__":
    main()
