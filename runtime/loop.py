"""The runtime control loop: run the profile's task sequence with its ONNX policies.

Time: the loop owns time. ``t`` advances by ``ctrl_dt`` per tick and every component receives it.
On a simulated backend nothing in the loop reads the wall clock (so two runs with one seed are
bit-identical); it runs as fast as it can or, with ``realtime``, sleeps to track wall-clock time.
On a hardware backend it paces on ``time.monotonic`` and counts deadline misses and jitter.

Faults never stop the loop (see :mod:`vias.runtime.safety`); Ctrl-C or an exception stops it,
and the Rerun recording is flushed and closed either way.
"""

from __future__ import annotations

import dataclasses
import json
import time
import uuid
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

import numpy as np

from .backends.base import BackendError
from .cell import NedCell
from .config import Profile
from .controller import Stopwatch, policy_spec
from .policy import OnnxPolicy, PolicyError
from .recorder import RunRecorder


HOMING_ACTION = np.array([0.0, 0.0, 0.0, -1.0])  # logged as the action of a homing tick: no motion asked, gripper open


@dataclass
class TaskOutcome:
    episode: int
    task: str
    success: bool
    ticks: int


class Terminated(KeyboardInterrupt):
    """Raised by ``vias-runtime``'s SIGTERM handler (``kill``, ``docker stop``, a service manager),
    so the run stops like on Ctrl-C: drives back to a safe state, log flushed and closed."""


@dataclass
class RunSummary:
    profile: str
    backend: str
    seed: int
    episodes: int = 0
    outcomes: list[TaskOutcome] = field(default_factory=list)
    ticks: int = 0
    sim_time: float = 0.0
    wall_time: float = 0.0
    faults: dict[str, int] = field(default_factory=dict)
    deadline_misses: int = 0
    jitter_ms_p99: float = 0.0
    rrd_path: str | None = None
    interrupted: str | None = None  # what stopped the run early: "Ctrl-C" or "SIGTERM"
    error: str | None = None
    backend_is_hw: bool = False
    link: str | None = None  # the hardware backend's one-line link summary
    policies: dict[str, str] = field(default_factory=dict)  # task -> provenance line (file, algorithm, critic, steps)
    robot: str = ""  # the profile's robot.name
    warnings: list[str] = field(default_factory=list)  # also printed with --quiet, which silences only progress
    previous_rrd: str | None = None  # where the recording that was at rrd_path before this run went

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else float("nan")

    def success_rate(self, task: str) -> tuple[int, int]:
        rows = [o for o in self.outcomes if o.task == task]
        return sum(o.success for o in rows), len(rows)

    def format(self) -> str:
        robot = f"robot {self.robot}, " if self.robot else ""
        lines = [f"vias-runtime: profile {self.profile} ({robot}backend {self.backend}), seed {self.seed}"]
        for task, line in self.policies.items():
            lines.append(f"  policy {task:<8} {line}")
        lines.append(f"  episodes        {self.episodes}")
        episodes_run = len({o.episode for o in self.outcomes})
        for task in dict.fromkeys([*self.policies, *(o.task for o in self.outcomes)]):
            s, n = self.success_rate(task)
            if n < episodes_run:  # a skill starts from the one before it: after a failure it is not run
                stopped = episodes_run - n
                lines.append(f"  success {task:<7} {s}/{n} (not run in {stopped} episode(s): the skill before it failed)")
            elif n:
                lines.append(f"  success {task:<7} {s}/{n}")
        lines.append(f"  ticks           {self.ticks}  ({self.sim_time:.2f} s of loop time)")
        lines.append(f"  real-time factor {self.real_time_factor:.1f}x  ({self.wall_time:.2f} s wall)")
        faults = ", ".join(f"{k}={v}" for k, v in sorted(self.faults.items())) or "none"
        lines.append(f"  faults          {faults}")
        if self.backend_is_hw:
            lines.append(f"  deadline misses {self.deadline_misses}, jitter p99 {self.jitter_ms_p99:.3f} ms")
            if self.link:
                lines.append(f"  link            {self.link}")
        if self.interrupted:
            lines.append(f"  interrupted     yes ({self.interrupted}); the log was flushed and closed")
        if self.error:
            lines.append(f"  stopped by      {self.error}")
        lines.append(f"  rerun log       {self.rrd_path or '(logging disabled)'}")
        if self.previous_rrd:
            lines.append(f"  earlier log     kept as {self.previous_rrd}")
        lines.extend(f"  warning         {w}" for w in self.warnings)
        return "\n".join(lines)


class Pacer:
    """Sleeps to keep tick k at ``start + k * ctrl_dt`` of the monotonic clock; counts misses.

    A late tick is counted and the schedule moves on from it: the deadlines after a stall (GC, a
    slow bus read) are ``ctrl_dt`` apart again from the late tick, not the missed deadlines of a
    fixed grid. Catching up on the old grid would send the ticks behind it back to back, each
    set-point planned and speed-checked for ``ctrl_dt`` but sent ~0 ms after the last, asking the
    drives for more than the velocity limit."""

    def __init__(self, ctrl_dt: float, clock=time.monotonic, sleep=time.sleep) -> None:
        # clock and sleep are the real ones except in tests, which drive the schedule with a fake
        # clock so that its logic is checked exactly, whatever else the machine is doing
        self.ctrl_dt = ctrl_dt
        self._clock, self._sleep = clock, sleep
        self.start = clock()
        self.k = 0
        self.misses = 0
        self.lateness: list[float] = []

    def wait(self) -> None:
        self.k += 1
        deadline = self.start + self.k * self.ctrl_dt
        now = self._clock()
        if now > deadline:
            self.misses += 1
            self.lateness.append(now - deadline)
            self.start = now - self.k * self.ctrl_dt  # the next tick is due one period from now
        else:
            self._sleep(deadline - now)
            self.lateness.append(max(0.0, self._clock() - deadline))


def policy_provenance(policy: OnnxPolicy) -> str:
    """One line from the file's metadata: which training produced this policy."""
    m = policy.metadata
    parts = [policy.path.name, m.get("vias.algo", "?")]
    if "vias.critic" in m:
        parts.append(f"critic {m['vias.critic']}" + (" (SIMULATED)" if m.get("vias.critic_simulated") == "true" else ""))
    if "vias.total_timesteps" in m:
        parts.append(f"{int(m['vias.total_timesteps']):,} steps")
    if "vias.seed" in m:
        parts.append(f"seed {m['vias.seed']}")
    if "vias.eval_success_rate" in m:
        parts.append(f"trained-env success {float(m['vias.eval_success_rate']):.2f}")
    # where it was trained, when that is not ned_sim's randomized twin (files from before these
    # keys existed were all trained there)
    trained_on = m.get("vias.train_profile", "ned_sim").split(" (")[0]
    if trained_on != "ned_sim":
        parts.append(f"trained on profile {trained_on}")
    try:
        layout = json.loads(m.get("vias.args", "{}")).get("layout", "random")
    except (ValueError, AttributeError):
        layout = "random"
    if layout != "random":
        parts.append(f"trained on the {layout} layout (block and placement point in one place)")
    return ", ".join(parts)


def load_policies(profile: Profile) -> dict[str, OnnxPolicy]:
    out = {}
    for task in dict.fromkeys(profile.task.sequence):
        given = getattr(profile.policy, task)
        path = profile.resolve(given)
        try:
            out[task] = OnnxPolicy(path, expect=policy_spec(task, profile))
        except PolicyError as e:
            if not path.exists() and not Path(given).is_absolute():  # say where a relative path was looked for
                raise PolicyError(f"{e} (policy.{task} = {given!r}: a relative policy path is taken from the repository "
                                  f"root, not from the profile's folder; give an absolute path for a file elsewhere)") from None
            raise
    return out


def keep_previous_recording(path: Path) -> Path | None:
    """Move a recording already at ``path`` aside (``<stem>.<its time>.rrd``) so that a new run does
    not truncate it: rerunning a command must not lose the log of the run before. Only a regular
    file is moved (a symlink, a device such as /dev/null or a pipe is written to as asked). Returns
    where it went, or None. A move the file system refuses is a BackendError, one line in the CLI."""
    if path.is_symlink() or not path.is_file():
        return None
    stamp = datetime.fromtimestamp(path.stat().st_mtime).strftime("%Y%m%d-%H%M%S")
    for k in range(1000):
        dest = path.with_name(f"{path.stem}.{stamp}{f'-{k}' if k else ''}{path.suffix}")
        if not dest.exists():
            try:
                path.rename(dest)
            except OSError as e:
                raise BackendError(f"cannot move the earlier recording {path} aside ({e.strerror or e}); "
                                   "move it or give another --rrd") from None
            return dest
    raise BackendError(f"{path}: 1,000 earlier recordings of the same second beside it; move some away")


def run(
    profile: Profile,
    *,
    seed: int,
    episodes: int | None = None,
    realtime: bool | None = None,
    rrd_path: str | None = None,
    spawn: bool = False,
    stopwatch: Stopwatch | None = None,
    policies: dict | None = None,
    progress=None,
    keep_previous_rrd: bool = False,
) -> RunSummary:
    """Run ``episodes`` episodes of the task sequence. Each episode resets the (simulated) cell.
    ``keep_previous_rrd``: move a recording already at ``rrd_path`` aside first (the CLI does), once
    the policies and the cell have loaded, so a run refused at start leaves the old log in place."""
    lg = profile.logging
    episodes = profile.task.episodes if episodes is None else episodes
    policies = policies if policies is not None else load_policies(profile)
    cell = NedCell(profile, stopwatch=stopwatch)
    sw = cell.sw
    hw = not cell.backend.simulated
    pace = hw or (profile.backend.realtime if realtime is None else realtime)
    summary = RunSummary(profile.name, cell.backend.name, seed, rrd_path=rrd_path if lg.enabled else None, backend_is_hw=hw,
                         robot=profile.robot.name,
                         policies={task: policy_provenance(pol) for task, pol in policies.items() if isinstance(pol, OnnxPolicy)})
    if lg.enabled and rrd_path and keep_previous_rrd:
        kept = keep_previous_recording(Path(rrd_path))
        if kept:
            summary.previous_rrd = str(kept)
            if progress:
                progress(f"the recording already at {rrd_path} was kept as {kept}")
    # one id per run: Rerun shows files that share an id as one recording, so two runs of a profile
    # and seed opened together would merge on one timeline (the logged data replay all the same)
    recording_id = f"{profile.name}-seed{seed}-{uuid.uuid4().hex[:8]}"
    recorder = RunRecorder(rrd_path, recording_id=recording_id, flush_ticks=lg.flush_ticks, spawn=spawn,
                           diagnostics=cell.backend.diagnostics if hw else None) if lg.enabled else None
    if recorder and recorder.warning:
        summary.warnings.append(recorder.warning)
        if progress:
            progress(recorder.warning)
    cam_every = max(1, int(round(1.0 / (lg.camera_hz * profile.rates.ctrl_dt)))) if lg.camera_hz > 0 else 0
    can_render = hasattr(cell.backend, "render")
    pacer = None
    n_faults_logged = 0
    tick = 0  # ticks done so far, read by the summary however the run ends
    wall0 = time.perf_counter()
    try:
        cell.open(seed)
        if recorder:
            recorder.log_static(_profile_text(_as_run(profile, seed, episodes, pace, spawn)), [f"joint_{i}" for i in range(1, 7)], list(profile.task.sequence), summary.policies)
        rng = np.random.default_rng(seed)
        if progress:
            progress(f"running {episodes} episode(s) of {' -> '.join(profile.task.sequence)} on '{cell.backend.name}'"
                     f"{' paced to real time' if pace else ''}; Ctrl-C stops and keeps the log")
        pacer = Pacer(profile.rates.ctrl_dt) if pace else None

        def log_camera(row: int, res) -> None:
            """The scene and the camera image, at the camera rate, on every kind of tick: a hand-over
            hold or homing is part of the run too (skipped until 18 Dec, which left gaps of up to 2 s)."""
            if cam_every and row % cam_every == 0:
                path = _tcp_path(cell) if res.tick.traj is not None else None
                recorder.log_scene(row, cell.t, res, path)
                if can_render:
                    recorder.log_image(row, cell.t, cell.backend.render("workspace_cam", lg.camera_width, lg.camera_height))

        def policy_free_ticks(results, action: np.ndarray) -> None:
            """Ticks the policy does not drive (hand-over holds, homing): logged with ``action``, paced.
            Their observation column is the one after the tick (no policy acted on one before it),
            where a policy tick logs the observation the policy was given; README says so."""
            nonlocal tick
            with sw.paused():  # the benchmark's stage figures are those of policy ticks
                for res in results:
                    row = tick
                    if recorder:
                        recorder.log_tick(row, cell.t, res.obs, action, res, -1)
                    tick += 1
                    if recorder:
                        recorder.log_faults(res.tick.faults, cell.t)
                        log_camera(row, res)
                    if pacer:
                        pacer.wait()

        for ep in range(episodes):
            summary.episodes = ep + 1
            obs = None
            for ti, task in enumerate(profile.task.sequence):
                if ti > 0:
                    # hand-over between skills: hold the TCP still with the gripper as it is, so the
                    # next skill starts from rest, as it did in its training episodes
                    hold = np.array([0.0, 0.0, 0.0, 1.0 if cell.ctrl.gripper_closing else -1.0])  # logged as the action
                    policy_free_ticks((cell.hold() for _ in range(profile.task.settle_ticks)), hold)
                    obs = cell.begin(task)
                elif profile.task.start == "home":
                    if recorder:
                        recorder.log_event(tick, cell.t, "task", f"episode {ep}: homing the arm", level="INFO")
                    policy_free_ticks(cell.home(task, profile.task.home_ticks), HOMING_ACTION)
                    obs = cell.begin(task)
                else:
                    obs = cell.reset(task, rng)
                if recorder:
                    recorder.log_event(tick, cell.t, "task", f"episode {ep}: start {task}", level="INFO")
                success, k = False, 0
                for k in range(1, profile.task.max_ticks + 1):
                    sw.tick()
                    action = policies[task](obs)
                    sw.lap("policy")
                    res = cell.step(action)
                    row = tick
                    if recorder:
                        recorder.log_tick(row, cell.t, obs, action, res, ti)
                    tick += 1  # counted once its row is logged: a Ctrl-C in the camera render below keeps the count right
                    if recorder:
                        recorder.log_faults(res.tick.faults, cell.t)
                        log_camera(row, res)
                    sw.lap("logging")
                    n_faults_logged += len(res.tick.faults)
                    obs = res.obs
                    if pacer:
                        pacer.wait()
                    if res.success:
                        success = True
                        break
                    if res.failed:
                        break
                summary.outcomes.append(TaskOutcome(ep, task, success, k))
                if recorder:
                    recorder.log_event(tick, cell.t, "task", f"episode {ep}: {task} {'succeeded' if success else 'failed'} after {k} ticks", level="INFO")
                if progress:
                    progress(f"episode {ep + 1}/{episodes}: {task} {'ok' if success else 'FAILED'} ({k} ticks)")
                if not success:
                    break  # the next skill needs this one's end state
    except KeyboardInterrupt as e:
        summary.interrupted = "SIGTERM" if isinstance(e, Terminated) else "Ctrl-C"
    except Exception as e:  # keep the log readable, then report
        summary.error = f"{type(e).__name__}: {e}"
        if recorder:
            recorder.log_event(tick, cell.t, "error", summary.error, level="ERROR")
        e.run_summary = summary  # filled in by the finally below; the CLI prints it with the error
        raise
    finally:
        try:
            summary.ticks = tick  # an interrupted run counts the ticks it did, not those up to its last whole task
            summary.wall_time = time.perf_counter() - wall0
            summary.sim_time = cell.t
            summary.faults = cell.ctrl.faults.counts()
            if hw:
                summary.link = cell.backend.link_summary()
            if pacer:
                summary.deadline_misses = pacer.misses
                summary.jitter_ms_p99 = float(np.percentile(pacer.lateness, 99) * 1e3) if pacer.lateness else 0.0
        finally:
            try:
                try:
                    cell.close()  # the drives first: back to a safe state before the log's flush takes its time
                except KeyboardInterrupt as e:
                    # a Ctrl-C (or SIGTERM) while the drives are confirming pre-operational: the bus is
                    # closed all the same (Backend.disconnect), and the run says it was cut short there
                    summary.interrupted = summary.interrupted or ("SIGTERM" if isinstance(e, Terminated) else "Ctrl-C")
                    summary.warnings.append("taking the drives down was interrupted: not every drive may have "
                                            "confirmed pre-operational (the bus was closed)")
                except BackendError as e:
                    # the drives could not all be taken down (a node that did not confirm
                    # pre-operational): logged, and the run's error unless one is already on its way
                    if recorder:
                        try:
                            recorder.log_event(tick, cell.t, "error", f"taking the drives down: {e}", level="ERROR")
                        except Exception:  # noqa: BLE001 - the recorder may be what failed; keep this error
                            pass
                    if summary.error is not None:
                        summary.warnings.append(f"taking the drives down also failed: {e}")
                    else:
                        summary.error = f"taking the drives down failed: {e}"
                        e.run_summary = summary
                        raise
            finally:
                if recorder:
                    recorder.close()  # and the log closed even if taking the drives down failed
                    if recorder.close_warning:
                        summary.warnings.append(recorder.close_warning)
    return summary


def _tcp_path(cell: NedCell, n: int = 8) -> np.ndarray | None:
    qs = cell.ctrl.tg.sample(n)
    return None if qs is None else np.array([cell.kin.tcp_position(q) for q in qs])


def _as_run(profile: Profile, seed: int, episodes: int, pace: bool, spawn: bool) -> Profile:
    """The profile with this run's command-line values in it (--seed, --episodes, pacing, viewer)."""
    return dataclasses.replace(profile, task=dataclasses.replace(profile.task, seed=seed, episodes=episodes),
                               backend=dataclasses.replace(profile.backend, realtime=pace),
                               logging=dataclasses.replace(profile.logging, spawn_viewer=spawn))


def _profile_text(profile: Profile) -> str:
    """The log's ``run/profile``: the file as written and the settings in effect. A profile that
    ``extends`` another sets only part of them in its own file (ned_sim_ppo: only the policies), so
    the file alone would leave a log reviewer without the rates and limits the run used."""
    settings = dataclasses.asdict(profile)
    settings.pop("origin", None)  # the loader's map of which file set each key: not a setting
    effective = json.dumps(settings, indent=1)
    try:
        with open(profile.path) as f:
            written = f"{profile.path}:\n\n```toml\n{f.read()}\n```"
    except OSError:
        written = "(the profile's file could not be read back)"
    return f"{written}\n\nIn effect (after `extends` and command-line overrides):\n\n```json\n{effective}\n```"
