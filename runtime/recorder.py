"""Rerun logging of a runtime run: everything, on ``tick`` and ``sim_time`` timelines.

Per-tick scalars (joint positions/velocities/commands, TCP and target, policy observation and
action, IK and trajectory figures) are buffered and sent as columns every ``flush_ticks`` ticks:
one ``send_columns`` call per entity instead of dozens of ``log`` calls per tick. Camera images,
the 3-D scene (TCP, target, block, planned TCP path) are rate-limited to ``camera_hz``. Faults
and events are logged immediately as text. ``close()`` flushes and closes the file, and the loop
calls it from ``finally`` so an interrupted run leaves a readable ``.rrd``.

The wall-clock ``log_time`` timeline is disabled, so what is recorded depends only on the run's
inputs; the recording id is derived from the profile and seed.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr

from .cell import StepResult
from .tasks.ned import OBS_LAYOUT


class RunRecorder:
    def __init__(self, path: str | Path | None, *, recording_id: str, flush_ticks: int = 250, spawn: bool = False,
                 diagnostics=None) -> None:
        self.path = Path(path) if path else None
        self.diagnostics = diagnostics  # () -> {name: value}: the backend's link figures, logged each tick
        self.rec = rr.RecordingStream("vias-runtime", recording_id=recording_id, send_properties=False)
        sinks = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        self.warning: str | None = None
        if spawn:
            try:
                # the viewer binary is installed beside this interpreter (rerun-sdk's `rerun`)
                import os
                import sys

                bindir = os.path.dirname(sys.executable)
                if bindir not in os.environ.get("PATH", "").split(os.pathsep):
                    os.environ["PATH"] = bindir + os.pathsep + os.environ.get("PATH", "")
                self.rec.spawn(connect=False)
                sinks.append(rr.GrpcSink())
            except Exception as e:  # no viewer binary or no display: keep the file, say so
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                self.warning = f"live viewer not started ({first}); recording to file only"
        if sinks:
            self.rec.set_sinks(*sinks)
        rr.set_log_time_enabled(False, recording=self.rec)
        rr.set_log_tick_enabled(False, recording=self.rec)
        self.flush_ticks = flush_ticks
        self._ticks: list[int] = []
        self._times: list[float] = []
        self._buf: dict[str, list[np.ndarray]] = defaultdict(list)
        self._closed = False

    # -- static context -------------------------------------------------------------------------
    def log_static(self, profile_text: str, joint_names: list[str], task_sequence: list[str], policies: dict[str, str] | None = None) -> None:
        self.rec.log("run/profile", rr.TextDocument(profile_text, media_type="text/markdown"), static=True)
        for task, line in (policies or {}).items():
            self.rec.log(f"run/policy/{task}", rr.TextDocument(line), static=True)
        self.rec.log("run/joints", rr.TextDocument(", ".join(joint_names)), static=True)
        self.rec.log("run/tasks", rr.TextDocument(" -> ".join(task_sequence)), static=True)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _at(self, tick: int, t: float) -> None:
        self.rec.set_time("tick", sequence=tick)
        self.rec.set_time("sim_time", duration=t)

    # -- per tick (buffered) --------------------------------------------------------------------
    def log_tick(self, tick: int, t: float, obs: np.ndarray, action: np.ndarray, res: StepResult, task_index: int) -> None:
        out = res.tick
        b = self._buf
        self._ticks.append(tick)
        self._times.append(t)
        b["joints/position"].append(res.state.joint_pos)
        b["joints/velocity"].append(res.state.joint_vel)
        b["joints/command"].append(out.command.joint_pos)
        b["gripper/opening"].append(np.array([res.state.gripper]))
        b["gripper/command"].append(np.array([out.command.gripper]))
        b["tcp/position"].append(out.tcp_now)
        b["tcp/target"].append(out.tcp_target)
        b["policy/observation"].append(obs.astype(np.float64))
        a = np.asarray(action, np.float64)
        b["policy/action"].append(a if np.isfinite(a).all() else np.nan_to_num(a, nan=np.nan))  # +-inf -> finite, NaN kept
        b["policy/reward"].append(np.array([res.reward]))
        b["task/index"].append(np.array([float(task_index)]))
        b["block/position"].append(res.state.objects["block"])
        if out.ik is not None:
            b["ik/residual_mm"].append(np.array([out.ik.pos_err * 1e3]))
            b["ik/iterations"].append(np.array([float(out.ik.iters)]))
        else:
            b["ik/residual_mm"].append(np.array([np.nan]))
            b["ik/iterations"].append(np.array([0.0]))
        if out.traj is not None:
            b["trajectory/setpoint_velocity"].append(out.traj.qd)
            b["trajectory/time_to_target"].append(np.array([out.traj.duration]))
        else:
            b["trajectory/setpoint_velocity"].append(np.zeros(6))
            b["trajectory/time_to_target"].append(np.array([0.0]))
        if self.diagnostics is not None:
            for k, v in self.diagnostics().items():
                b[f"backend/{k}"].append(np.array([v]))
        if len(self._ticks) >= self.flush_ticks:
            self.flush()

    # -- immediate -------------------------------------------------------------------------------
    def log_event(self, tick: int, t: float, kind: str, text: str, level: str = "WARN") -> None:
        self._at(tick, t)
        self.rec.log(f"events/{kind}", rr.TextLog(text, level=level))

    def log_scene(self, tick: int, t: float, res: StepResult, tcp_path: np.ndarray | None) -> None:
        self._at(tick, t)
        out = res.tick
        self.rec.log("world/tcp", rr.Points3D([out.tcp_now], radii=0.006, colors=[(255, 160, 0)]))
        self.rec.log("world/tcp_target", rr.Points3D([out.tcp_target], radii=0.004, colors=[(0, 160, 255)]))
        self.rec.log("world/block", rr.Boxes3D(centers=[res.state.objects["block"]], half_sizes=[(0.0125,) * 3], colors=[(220, 30, 30)]))
        self.rec.log("world/place_point", rr.Points3D([res.state.objects["place_point"]], radii=0.02, colors=[(30, 220, 60)]))
        if tcp_path is not None and len(tcp_path) > 1:
            self.rec.log("world/planned_tcp_path", rr.LineStrips3D([tcp_path], colors=[(0, 160, 255)]))

    def log_image(self, tick: int, t: float, image: np.ndarray) -> None:
        self._at(tick, t)
        self.rec.log("camera/workspace_cam", rr.Image(image).compress(jpeg_quality=85))

    def log_stats(self, tick: int, t: float, stats: dict[str, float], prefix: str) -> None:
        self._at(tick, t)
        for k, v in stats.items():
            self.rec.log(f"{prefix}/{k}", rr.Scalars(float(v)))

    # -- flushing --------------------------------------------------------------------------------
    def flush(self) -> None:
        if not self._ticks:
            return
        idx = [rr.TimeColumn("tick", sequence=np.asarray(self._ticks)), rr.TimeColumn("sim_time", duration=np.asarray(self._times))]
        for name, rows in self._buf.items():
            self.rec.send_columns(name, indexes=idx, columns=rr.Scalars.columns(scalars=np.vstack(rows)))
        self._ticks.clear()
        self._times.clear()
        self._buf.clear()

    def close(self) -> None:
        if self._closed:
            return
        self.flush()
        self.rec.flush()
        self.rec.disconnect()
        self._closed = True


OBS_NAMES = [f"{name}[{i}]" for name, n in OBS_LAYOUT for i in range(n)]


def read_scalars(path: str | Path, entity: str, timeline: str = "tick") -> tuple[np.ndarray, np.ndarray]:
    """(times, values[n, k]) of a scalar entity read back from an ``.rrd`` on a sequence timeline (tests, tools)."""
    from rerun.chunk import RrdReader

    ticks, vals = [], []
    entity = "/" + entity.lstrip("/")
    for chunk in RrdReader(str(path)).stream():
        if chunk.entity_path != entity:
            continue
        rb = chunk.to_record_batch()
        names = rb.schema.names
        if timeline not in names:
            continue
        key = next(k for k in names if k.startswith("Scalars"))
        ticks += rb.column(timeline).to_pylist()
        vals += rb.column(key).to_pylist()
    order = np.argsort(ticks, kind="stable")
    return np.asarray(ticks)[order], np.asarray(vals, dtype=np.float64)[order]
