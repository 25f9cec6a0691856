"""Rerun logging of a runtime run: everything, on ``tick`` and ``sim_time`` timelines.

Per-tick scalars (joint positions/velocities, the commands as the backend applied them, TCP and target, policy observation and
action, IK and trajectory figures) are buffered and sent as columns every ``flush_ticks`` ticks:
one ``send_columns`` call per entity instead of dozens of ``log`` calls per tick. Camera images,
the 3-D scene (TCP, target, block, planned TCP path) are rate-limited to ``camera_hz``. Faults
and events are logged immediately as text. ``close()`` flushes and closes the file, and the loop
calls it from ``finally`` so an interrupted run leaves a readable ``.rrd``.

The wall-clock ``log_time`` timeline is disabled, so the logged data depend only on the run's
inputs (the file's bytes do not: Rerun's chunk ids differ run to run). The recording id is the
profile and seed plus a per-run suffix, so two runs opened together stay two recordings.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np
import rerun as rr

from .cell import StepResult
from .controller import ACTION_DIM
from .tasks.ned import OBS_DIM, OBS_LAYOUT


# The per-tick scalar streams and their widths: one row of a preallocated buffer per tick, sent as
# one column per stream at each flush (filling rows costs less than collecting small arrays and
# stacking them at the flush).
TICK_STREAMS: tuple[tuple[str, int], ...] = (
    ("joints/position", 6),
    ("joints/velocity", 6),
    ("joints/command", 6),
    ("gripper/opening", 1),
    ("gripper/command", 1),
    ("tcp/position", 3),
    ("tcp/target", 3),
    ("policy/observation", OBS_DIM),
    ("policy/action", ACTION_DIM),
    ("policy/reward", 1),
    ("task/index", 1),
    ("block/position", 3),
    ("ik/residual_mm", 1),
    ("ik/iterations", 1),
    ("trajectory/setpoint_velocity", 6),
    ("trajectory/time_to_target", 1),
    ("safety/workspace_clamped", 1),  # 1 where the policy's TCP target was clamped into the workspace box
)


def _columns() -> dict[str, slice]:
    out, i = {}, 0
    for name, w in TICK_STREAMS:
        out[name] = slice(i, i + w)
        i += w
    return out


_COLS = _columns()  # where each stream's columns are in a row
_OFF = {name: (sl.start if sl.stop - sl.start == 1 else sl) for name, sl in _COLS.items()}  # the same, an index for width 1
TICK_WIDTH = sum(w for _, w in TICK_STREAMS)


def _obs_slice(name: str) -> slice:
    start = 0
    for field_name, width in OBS_LAYOUT:
        if field_name == name:
            return slice(start, start + width)
        start += width
    raise KeyError(name)


_OBS_TCP = _obs_slice("tcp_pos")  # the TCP after the tick, from the observation built from the state after it


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _no_display() -> bool:
    """Linux without an X or Wayland display, where the viewer cannot open a window."""
    return sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
                                                    or os.environ.get("WAYLAND_SOCKET"))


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
        self.close_warning: str | None = None  # a live viewer that could not be reached at the end
        self._live = False
        if spawn and _no_display():
            # the viewer would start, fail to open a window and exit, and the stream to it would
            # then fail the log's last flush after 7 s of retries (a traceback, no summary)
            spawn = False
            self.warning = "live viewer not started (no display: DISPLAY and WAYLAND_DISPLAY are unset); recording to file only"
        if spawn:
            try:
                # the viewer binary is installed beside this interpreter (rerun-sdk's `rerun`)
                bindir = os.path.dirname(sys.executable)
                if bindir not in os.environ.get("PATH", "").split(os.pathsep):
                    os.environ["PATH"] = bindir + os.pathsep + os.environ.get("PATH", "")
                self.rec.spawn(connect=False)
                sinks.append(rr.GrpcSink())
                self._live = True
            except Exception as e:  # no viewer binary or no display: keep the file, say so
                self.warning = f"live viewer not started ({_first_line(e)}); recording to file only"
        if sinks:
            self.rec.set_sinks(*sinks)
        rr.set_log_time_enabled(False, recording=self.rec)
        rr.set_log_tick_enabled(False, recording=self.rec)
        if flush_ticks < 1:
            raise ValueError(f"flush_ticks must be at least 1, got {flush_ticks}")
        self.flush_ticks = flush_ticks
        self._ticks: list[int] = []
        self._times: list[float] = []
        self._rows: np.ndarray | None = None  # [flush_ticks, TICK_WIDTH]: this flush's rows of the TICK_STREAMS
        self._buf: dict[str, list[np.ndarray]] = defaultdict(list)  # the backend's diagnostics (their names vary)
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
        n = len(self._ticks)
        if self._rows is None:
            self._rows = np.empty((self.flush_ticks, TICK_WIDTH))
        row = self._rows[n]
        row[:] = np.nan  # a stream the code below fails to fill can never show an earlier tick's values
        o = _OFF
        row[o["joints/position"]] = res.state.joint_pos
        row[o["joints/velocity"]] = res.state.joint_vel
        row[o["joints/command"]] = res.applied.joint_pos  # as applied: after the backend's clip and rounding
        row[o["gripper/opening"]] = res.state.gripper
        row[o["gripper/command"]] = res.applied.gripper
        # after the tick, as the joints beside it (the controller's tcp_now is the TCP it planned from,
        # before the tick: logged so until 18 Dec, 4 mm behind its own row)
        row[o["tcp/position"]] = res.obs[_OBS_TCP]
        row[o["tcp/target"]] = out.tcp_target
        row[o["policy/observation"]] = obs
        a = np.asarray(action, np.float64)
        # a wrong-shaped action (a fault the safety layer held on) is logged as NaN; +-inf as the
        # largest finite values, NaN kept
        row[o["policy/action"]] = (a if np.isfinite(a).all() else np.nan_to_num(a, nan=np.nan)) if a.shape == (ACTION_DIM,) else np.nan
        row[o["policy/reward"]] = res.reward
        row[o["task/index"]] = task_index
        row[o["safety/workspace_clamped"]] = float(out.workspace_clamped)
        row[o["block/position"]] = res.state.objects["block"]
        if out.ik is not None:
            row[o["ik/residual_mm"]] = out.ik.pos_err * 1e3
            row[o["ik/iterations"]] = out.ik.iters
        else:
            row[o["ik/residual_mm"]] = np.nan
            row[o["ik/iterations"]] = 0.0
        if out.traj is not None:
            row[o["trajectory/setpoint_velocity"]] = out.traj.qd
            row[o["trajectory/time_to_target"]] = out.traj.duration
        else:
            row[o["trajectory/setpoint_velocity"]] = 0.0
            row[o["trajectory/time_to_target"]] = 0.0
        diag = self.diagnostics() if self.diagnostics is not None else {}
        diag_rows = [(f"backend/{k}", np.array([v])) for k, v in diag.items()]
        # the tick counts only once its row is complete: an exception above (Ctrl-C included)
        # leaves it out of the log rather than half-written. The diagnostics columns grow with the
        # tick, after everything that can raise, or one longer column would make Rerun drop that
        # stream's whole batch at the flush
        for key, v in diag_rows:
            self._buf[key].append(v)
        self._ticks.append(tick)
        self._times.append(t)
        if n + 1 >= self.flush_ticks:
            self.flush()

    # -- immediate -------------------------------------------------------------------------------
    def log_event(self, tick: int, t: float, kind: str, text: str, level: str = "WARN") -> None:
        self._at(tick, t)
        self.rec.log(f"events/{kind}", rr.TextLog(text, level=level))

    def log_faults(self, faults, t: float) -> None:
        """A tick's fault events, stamped on ``sim_time`` with its row's time ``t`` (after the step)."""
        for ev in faults:
            self.log_event(ev.tick, t, ev.kind, ev.detail)

    def log_scene(self, tick: int, t: float, res: StepResult, tcp_path: np.ndarray | None) -> None:
        self._at(tick, t)
        out = res.tick
        self.rec.log("world/tcp", rr.Points3D([res.obs[_OBS_TCP]], radii=0.006, colors=[(255, 160, 0)]))  # after the tick, as the block
        self.rec.log("world/tcp_target", rr.Points3D([out.tcp_target], radii=0.004, colors=[(0, 160, 255)]))
        self.rec.log("world/block", rr.Boxes3D(centers=[res.state.objects["block"]], half_sizes=[(0.0125,) * 3], colors=[(220, 30, 30)]))
        self.rec.log("world/place_point", rr.Points3D([res.state.objects["place_point"]], radii=0.02, colors=[(30, 220, 60)]))
        if tcp_path is not None and len(tcp_path) > 1:
            self.rec.log("world/planned_tcp_path", rr.LineStrips3D([tcp_path], colors=[(0, 160, 255)]))
        else:  # no live plan (after a reset or a stop): clear the last one, or the viewer keeps showing it
            self.rec.log("world/planned_tcp_path", rr.Clear(recursive=False))

    def log_image(self, tick: int, t: float, image: np.ndarray) -> None:
        self._at(tick, t)
        self.rec.log("camera/workspace_cam", rr.Image(image).compress(jpeg_quality=85))

    def log_stats(self, tick: int, t: float, stats: dict[str, float], prefix: str) -> None:
        self._at(tick, t)
        for k, v in stats.items():
            self.rec.log(f"{prefix}/{k}", rr.Scalars(float(v)))

    # -- flushing --------------------------------------------------------------------------------
    def flush(self) -> None:
        """Send the buffered ticks, one batch per stream. Ctrl-C and SIGTERM are held off until the
        batch is out and the buffers are clear: an interrupt between two sends used to leave the
        streams sent so far to be sent again at close (duplicate rows), or the buffers half cleared."""
        if not self._ticks:
            return
        with _signals_held():
            n = len(self._ticks)
            idx = [rr.TimeColumn("tick", sequence=np.asarray(self._ticks)), rr.TimeColumn("sim_time", duration=np.asarray(self._times))]
            for name, sl in _COLS.items():
                self.rec.send_columns(name, indexes=idx, columns=rr.Scalars.columns(scalars=self._rows[:n, sl]))
            for name, rows in self._buf.items():
                self.rec.send_columns(name, indexes=idx, columns=rr.Scalars.columns(scalars=np.vstack(rows)))
            self._ticks.clear()
            self._times.clear()
            self._buf.clear()

    def close(self) -> None:
        if self._closed:
            return
        try:
            self.flush()
        finally:
            try:
                self.rec.flush()
            except Exception as e:  # noqa: BLE001
                if not self._live:
                    raise
                # the live viewer went away (closed, or it could not open a window): the file sink
                # was flushed with the rest; the run says so instead of ending on a traceback
                self.close_warning = f"live viewer unreachable at the end ({_first_line(e)}); the file is complete"
            finally:
                self.rec.disconnect()  # the file is closed even if sending the last ticks failed
                self._closed = True


@contextlib.contextmanager
def _signals_held():
    """Hold off SIGINT and SIGTERM for the duration: their Python handlers are swapped for one that
    only notes the signal, and the first one noted is handed to its own handler as soon as the block
    ends (Ctrl-C then raises there). Blocking the signal mask would not do: a process-directed
    signal goes to any thread that does not block it, such as Rerun's. Outside the main thread,
    where Python runs no signal handlers, a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    noted: list[int] = []
    held = (signal.SIGINT, signal.SIGTERM)
    before = {sig: signal.signal(sig, lambda signum, frame: noted.append(signum)) for sig in held}
    try:
        yield
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)
        if noted:
            handler = before[noted[0]]
            if callable(handler):
                handler(noted[0], None)
            elif handler == signal.SIG_DFL:
                signal.raise_signal(noted[0])  # what it would have done: end the process


OBS_NAMES = [f"{name}[{i}]" for name, n in OBS_LAYOUT for i in range(n)]


def read_scalars(path: str | Path, entity: str, timeline: str = "tick") -> tuple[np.ndarray, np.ndarray]:
    """(times, values[n, k]) of a scalar entity read back from an ``.rrd`` (tests, tools). On the
    ``tick`` sequence timeline the times are the tick numbers; on ``sim_time`` (a duration timeline)
    they are seconds. Their nanoseconds are read as integers: pyarrow's ``to_pylist`` refuses to
    turn a nanosecond duration into a ``timedelta`` (microseconds) without pandas."""
    import pyarrow as pa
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
        col = rb.column(timeline)
        if pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type):
            unit = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}[col.type.unit]
            ticks += [None if v is None else v * unit for v in col.cast(pa.int64()).to_pylist()]
        else:
            ticks += col.to_pylist()
        vals += rb.column(key).to_pylist()
    order = np.argsort(ticks, kind="stable")
    return np.asarray(ticks)[order], np.asarray(vals, dtype=np.float64)[order]
