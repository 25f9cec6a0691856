"""CAN-bus joint drives through python-can: the Ned arm's hardware backend.

Speaks the frames of :mod:`.can_wire` (a CANopen-framed subset: NMT, SYNC, RPDO1/TPDO1, EMCY,
heartbeat) as the bus master. The lifecycle maps onto the drives' NMT states::

    connect     open the bus; NMT reset-communication; wait for every node's boot-up
    activate    NMT start; wait for every node's OPERATIONAL heartbeat (the state is read by the
                first read)
    read        TIME (the loop time) and SYNC, then one TPDO1 (position, velocity) from every node
                within sync_timeout_ms
    write       clip to the model's joint limits; one RPDO1 (target) per node; returns what was sent
    deactivate  NMT pre-operational, confirmed by every node's heartbeat; a node that does not
                confirm is sent it again, addressed to it, and one that still does not is a
                BackendError naming it (raised after the attempt; disconnect still closes the bus).
                The drives stop exchanging PDOs and keep their last target; their power stage is
                not switched off (the CiA 402 state machine is not implemented, see can_wire)
    disconnect  shut the bus down

A node that does not answer in time, an EMCY from any drive (other than 0x0000, "no error"), a
heartbeat from an active node that is not OPERATIONAL (a drive that rebooted or was stopped), or a
frame that does not decode raises :class:`BackendError` with the node and the reason: the loop then
records the error, flushes and closes the Rerun log and stops (a drive off the bus is not something
to keep commanding through). An EMCY is remembered: read and write keep raising it until the next
activate. CAN error frames, remote frames and 29-bit frames are not drive traffic and are skipped.

``backend.options`` (typed, validated with the profile's own rules) choose the bus and the nodes.
``drives = "simulated"`` starts :class:`.can_sim_drives.SimulatedDriveChain` on the same bus (the
MuJoCo twin behind simulated drive nodes), and ``perception = "simulated"`` takes the object
positions from its plant. With ``drives = "hardware"`` nothing is simulated here: the frames go to
whatever answers on the bus, and objects come from ``perception = "static"`` positions.

Latency: the loop writes, then reads, so SYNC goes out right after the period's targets. A drive
that samples its actual position at SYNC (CiA 402 does) then reports the state from the start of
the period, one control period older than the twin's reading; the simulated drives answer with the
state at the end of the period instead and do not show it. The twin's ``read_delay_ticks`` option
(profile ``ned_sim_bus_latency``) measures what that costs a policy.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import can
import numpy as np

from ..config import ProfileError, blamed, parse_table
from ..kinematics import ARM_JOINTS, joint_ranges
from . import can_wire as w
from . import gc_guard
from .base import Backend, BackendError, JointCommand, RobotState, check_points

DRIVES = ("hardware", "simulated")
PERCEPTION = ("static", "simulated")
SIM_SCENE_METHODS = ("set_scene", "settle", "set_place_point")
MAX_TIMEOUT_MS = 60_000.0  # a minute: longer is a typo (and past what the monotonic clock arithmetic is given)


@dataclass(frozen=True)
class CanOptions:
    interface: str = "virtual"  # python-can interface: "virtual" (in-process bus), "socketcan", "pcan", ...
    channel: str = "vias-ned"  # bus channel, e.g. "can0" for socketcan
    bitrate: int = 1_000_000  # [bit/s] (ignored by the virtual interface)
    joint_nodes: list[int] = field(default_factory=lambda: [1, 2, 3, 4, 5, 6])  # node id of joint_1..joint_6
    gripper_node: int = 7
    sync_timeout_ms: float = 50.0  # every TPDO1 must arrive within this after SYNC
    boot_timeout_ms: float = 1000.0  # boot-up / OPERATIONAL heartbeats must arrive within this
    drives: str = "hardware"  # "hardware" | "simulated" (start the simulated drive chain on the bus)
    perception: str = "static"  # "static" (the positions below) | "simulated" (the simulated chain's plant)
    block: list[float] = field(default_factory=lambda: [0.25, 0.0, 0.0125])  # [m] static perception
    place_point: list[float] = field(default_factory=lambda: [0.22, 0.15, 0.0005])


def parse_options(profile) -> CanOptions:
    """The CAN backend's ``backend.options``, checked; an error names the file that set the field."""
    with blamed(profile):
        return _parse_options(profile)


def _parse_options(profile) -> CanOptions:
    src = profile.path or profile.name
    o = parse_table(CanOptions, dict(profile.backend.options), "backend.options", src)
    nodes = [*o.joint_nodes, o.gripper_node]
    if len(o.joint_nodes) != len(ARM_JOINTS):
        raise ProfileError(f"{src}: field 'backend.options.joint_nodes' must list {len(ARM_JOINTS)} node ids")
    if len(set(nodes)) != len(nodes) or not all(1 <= n <= 127 for n in nodes):
        raise ProfileError(f"{src}: field 'backend.options.joint_nodes'/'gripper_node' must be distinct node ids in 1..127")
    if o.drives not in DRIVES:
        raise ProfileError(f"{src}: field 'backend.options.drives' must be one of {', '.join(DRIVES)}, got {o.drives!r}")
    if o.perception not in PERCEPTION:
        raise ProfileError(f"{src}: field 'backend.options.perception' must be one of {', '.join(PERCEPTION)}, got {o.perception!r}")
    if o.perception == "simulated" and o.drives != "simulated":
        raise ProfileError(f"{src}: field 'backend.options.perception' = 'simulated' needs backend.options.drives = 'simulated'")
    if o.drives == "hardware" and profile.task.start == "reset":
        raise ProfileError(f"{src}: field 'task.start' = 'reset' needs backend.options.drives = 'simulated' (real drives cannot reset the scene; use start = 'home')")
    check_points(o, ("block", "place_point"), src)
    if o.bitrate <= 0:
        raise ProfileError(f"{src}: field 'backend.options.bitrate' must be positive, got {o.bitrate}")
    for name in ("sync_timeout_ms", "boot_timeout_ms"):
        v = getattr(o, name)
        if not 0 < v <= MAX_TIMEOUT_MS:
            raise ProfileError(f"{src}: field 'backend.options.{name}' must be in (0, {MAX_TIMEOUT_MS:.0f}] ms, got {v}")
    if o.perception == "static" and profile.task.start == "reset":
        raise ProfileError(f"{src}: field 'backend.options.perception' = 'static' cannot follow a scene reset "
                           f"(task.start = 'reset' moves the block; static perception would report the fixed "
                           f"backend.options.block): use backend.options.perception = 'simulated' or task.start = 'home'")
    ms = profile.rates.ctrl_dt * 1000.0
    if abs(ms - round(ms)) > 1e-9 or round(ms) < 1:
        raise ProfileError(f"{src}: field 'rates.ctrl_dt' must be a whole number of milliseconds for the CAN backend (TIME frames carry ms)")
    return o


class _BusFailure(BackendError):
    """The bus itself refused a send or a receive (not a drive's report)."""


class CanDrives(Backend):
    name = "can"
    simulated = False  # the loop paces on the monotonic clock and counts deadline misses

    def __init__(self, profile, *, silent_nodes: tuple[int, ...] = (), silent_from_sync: int = 0) -> None:
        super().__init__(profile)
        self.opts = parse_options(profile)  # bad options fail at construction, before any bus is opened
        self._silent = (silent_nodes, silent_from_sync)  # fault injection for the simulated chain (tests)
        self.bus: can.BusABC | None = None
        self.peer = None
        self._sync_counter = 0
        self._fault: str | None = None  # the last EMCY, raised again by read/write until the next activate
        self._rtts: list[float] = []  # [s] SYNC sent -> the last node's TPDO1 received, one per read
        self._operational = False  # between a confirmed activate and deactivate: every heartbeat must say OPERATIONAL
        self.frames_out = self.frames_in = 0

    # -- naming ---------------------------------------------------------------------------------
    @property
    def where(self) -> str:
        return f"{self.opts.interface}:{self.opts.channel}"

    def _node_name(self, n: int) -> str:
        o = self.opts
        return ARM_JOINTS[o.joint_nodes.index(n)] if n in o.joint_nodes else "gripper"

    # -- sim-only scene control, present only with the simulated drive chain --------------------
    def __getattr__(self, name: str):
        if name in SIM_SCENE_METHODS:
            peer = self.__dict__.get("peer")
            if peer is not None:
                return getattr(peer, name)
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")

    # -- bus helpers ----------------------------------------------------------------------------
    def _send(self, arbitration_id: int, data: bytes) -> None:
        try:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        except can.CanError as e:
            raise _BusFailure(f"CAN send on {self.where} failed: {e}") from None
        self.frames_out += 1

    def _recv(self, timeout: float) -> can.Message | None:
        """The next drive frame (error, remote and 29-bit frames skipped), or None at the timeout,
        also when skipped frames keep arriving past it."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                msg = self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            except can.CanError as e:
                raise _BusFailure(f"CAN receive on {self.where} failed: {e}") from None
            if msg is None:
                return None
            self.frames_in += 1
            if not w.is_drive_frame(msg):
                if time.monotonic() >= deadline:
                    return None
                continue
            self._check_frame(msg)
            return msg

    def _drain(self) -> None:
        """Discard what arrived since the last exchange, except that an EMCY, or a heartbeat saying
        a drive left OPERATIONAL, still stops the run. Every queued frame is read, error frames
        included (until 18 Dec the first one ended the clearing, and an older TPDO1 behind it was
        taken for this period's). A queue that does not run dry within ``sync_timeout_ms`` is a bus
        too busy to tell this period's answers from older ones: an error, not an endless loop."""
        limit = self.opts.sync_timeout_ms / 1e3
        deadline = time.monotonic() + limit
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except can.CanError as e:
                raise BackendError(f"CAN receive on {self.where} failed: {e}") from None
            if msg is None:
                return
            self.frames_in += 1
            if w.is_drive_frame(msg):
                self._check_frame(msg)
            if time.monotonic() >= deadline:
                raise BackendError(f"CAN {self.where}: frames kept arriving for {limit * 1e3:.0f} ms while clearing the "
                                   f"receive queue before an exchange; the bus is too busy for this period")

    def _check_frame(self, msg: can.Message) -> None:
        """An EMCY (other than "no error") from a drive, or, while the drives are active, a heartbeat
        from one that is not OPERATIONAL (a boot-up after a reboot, a stop): a BackendError naming it."""
        k, node = w.kind_of(msg.arbitration_id)
        if k == "heartbeat" and self._operational and node in self._all_nodes:
            state = msg.data[0] if len(msg.data) == 1 else None
            if state != w.STATE_OPERATIONAL:
                what = {w.STATE_BOOTUP: "booted up again (it rebooted)", w.STATE_STOPPED: "is STOPPED",
                        w.STATE_PRE_OPERATIONAL: "is PRE-OPERATIONAL"}.get(state, f"sent heartbeat {bytes(msg.data).hex()}")
                self._fault = f"CAN {self.where}: node {node} ({self._node_name(node)}) {what}: it left OPERATIONAL mid-run"
                raise BackendError(self._fault)
            return
        if k == "emcy" and node in self._all_nodes:
            code, _ = self._decode(w.decode_emcy, msg, node)
            if code == w.EMCY_NO_ERROR:
                return  # a drive reporting that its fault cleared
            self._fault = (f"CAN {self.where}: node {node} ({self._node_name(node)}) sent EMCY "
                           f"0x{code:04X} ({w.EMCY_MEANING.get(code, 'unknown error')})")
            raise BackendError(self._fault)

    def _decode(self, fn, msg: can.Message, node: int):
        try:
            return fn(msg.data)
        except w.WireError as e:
            raise BackendError(f"CAN {self.where}: bad frame 0x{msg.arbitration_id:03X} from node {node} "
                               f"({self._node_name(node)}): {e}") from None

    def _names(self, nodes) -> str:
        return ", ".join(f"{n} ({self._node_name(n)})" for n in sorted(nodes))

    def _gather(self, want: frozenset[int], kind: str, timeout_s: float, got: dict[int, can.Message],
                accept=lambda data: True, reports: list[str] | None = None) -> None:
        """Frames of ``kind`` from the nodes in ``want`` into ``got``, until all arrived or the
        timeout (``got`` keeps what came if a frame on the way raises). With ``reports``, a drive's
        report on the way (an EMCY, a heartbeat out of state) is noted there and the gathering goes
        on; a failure of the bus itself still raises."""
        deadline = time.monotonic() + timeout_s
        while len(got) < len(want):
            try:
                msg = self._recv(deadline - time.monotonic())
            except _BusFailure:
                raise
            except BackendError as e:
                if reports is None:
                    raise
                reports.append(str(e))
                if time.monotonic() >= deadline:
                    return
                continue
            if msg is not None:
                k, node = w.kind_of(msg.arbitration_id)
                if k == kind and node in want and accept(bytes(msg.data)):
                    got[node] = msg
                    continue
            if msg is None or time.monotonic() >= deadline:  # the deadline holds while other traffic keeps coming
                return

    def _collect(self, want: frozenset[int], kind: str, timeout_s: float, what: str, accept=lambda data: True) -> dict[int, can.Message]:
        """Frames of ``kind`` from every node in ``want``, or a BackendError naming those that did not answer."""
        got: dict[int, can.Message] = {}
        self._gather(want, kind, timeout_s, got, accept)
        if len(got) < len(want):
            raise BackendError(f"CAN {self.where}: no {what} from node(s) {self._names(want - set(got))} within {timeout_s * 1e3:.0f} ms")
        return got

    def _nmt_and_wait(self, command: int, state: int, what: str) -> None:
        """Send an NMT command to all nodes and wait until every node's heartbeat reports ``state``."""
        self._send(*w.nmt(command))
        self._collect(self._all_nodes, "heartbeat", self.opts.boot_timeout_ms / 1e3, what,
                      accept=lambda d: len(d) == 1 and d[0] == state)

    def _check_fault(self) -> None:
        if self._fault is not None:
            raise BackendError(self._fault)

    # -- lifecycle ------------------------------------------------------------------------------
    def _connect(self) -> None:
        o = self.opts
        self._all_nodes = frozenset((*o.joint_nodes, o.gripper_node))
        try:
            ranges = joint_ranges(self.profile.resolve(self.profile.robot.kinematics), (*ARM_JOINTS, "finger_left"))
        except ValueError as e:
            raise BackendError(f"robot.kinematics: no joint ranges for the drives: {e}") from None
        self.arm_range, self.finger_range = ranges[:-1], ranges[-1]
        try:
            self.bus = can.Bus(interface=o.interface, channel=o.channel, bitrate=o.bitrate, receive_own_messages=False)
        except (can.CanError, OSError, ValueError, ImportError) as e:
            raise BackendError(f"cannot open CAN bus {self.where}: {e}") from None
        try:
            if o.drives == "simulated":
                from .can_sim_drives import SimulatedDriveChain

                self.peer = SimulatedDriveChain(self.profile, interface=o.interface, channel=o.channel, joint_nodes=o.joint_nodes,
                                                gripper_node=o.gripper_node, period=self.profile.rates.ctrl_dt,
                                                silent_nodes=self._silent[0], silent_from_sync=self._silent[1])
                self.peer.start()
            self._drain()
            self._nmt_and_wait(w.NMT_RESET_COMMUNICATION, w.STATE_BOOTUP, "boot-up")
        except BaseException:
            self._shutdown()
            raise

    def _activate(self, seed: int | None) -> None:
        self._fault = None
        self._operational = False
        gc_guard.hold(self)  # no full garbage collection while the drives run on SYNC deadlines
        self._drain()
        self._nmt_and_wait(w.NMT_START, w.STATE_OPERATIONAL, "OPERATIONAL heartbeat")
        self._operational = True

    def _deactivate(self) -> None:
        try:
            self._take_drives_down()
        finally:
            gc_guard.release(self)

    def _take_drives_down(self) -> None:
        """Also after a fault: the drives must leave OPERATIONAL whatever happened before. NMT
        pre-operational to all; the nodes that do not confirm it get it again, addressed to each.
        An EMCY or a refused send on the way does not stop the attempt. A node that never confirms
        is a BackendError naming it: until 18 Dec that was passed over in silence, and the run ended
        as if every drive had stopped, with one perhaps still OPERATIONAL."""
        self._operational = False
        timeout = self.opts.boot_timeout_ms / 1e3
        pending, problems = set(self._all_nodes), []
        for addressed in (False, True):
            got: dict[int, can.Message] = {}
            try:
                if addressed:
                    for n in sorted(pending):
                        self._send(*w.nmt(w.NMT_PRE_OPERATIONAL, n))
                else:
                    self._send(*w.nmt(w.NMT_PRE_OPERATIONAL))
                # EMCYs on the way (several drives reporting one undervoltage) are noted, and the
                # heartbeats queued behind them still read: one ended the round before
                self._gather(frozenset(pending), "heartbeat", timeout, got,
                             accept=lambda d: len(d) == 1 and d[0] == w.STATE_PRE_OPERATIONAL, reports=problems)
            except BackendError as e:  # the bus refused a send or a receive: try once more, then report
                problems.append(str(e))
            pending -= set(got)
            if not pending:
                return
        why = f" (on the way: {problems[-1]})" if problems else ""
        raise BackendError(f"CAN {self.where}: node(s) {self._names(pending)} did not confirm PRE-OPERATIONAL within "
                           f"{timeout * 1e3:.0f} ms, sent to all and then to each: they may still be OPERATIONAL and "
                           f"acting on SYNC{why}")

    def _disconnect(self) -> None:
        self._shutdown()

    def _shutdown(self) -> None:
        gc_guard.release(self)  # a no-op after deactivate; here for a way out that skipped it
        try:
            if self.peer is not None:
                self.peer.close()
        finally:
            self.peer = None
            if self.bus is not None:
                self.bus.shutdown()
                self.bus = None

    # -- link figures -------------------------------------------------------------------------
    def diagnostics(self) -> dict[str, float]:
        return {"sync_round_trip_ms": self._rtts[-1] * 1e3 if self._rtts else float("nan"),
                "frames_out": float(self.frames_out), "frames_in": float(self.frames_in)}

    def link_summary(self) -> str | None:
        if not self._rtts:
            return None
        r = np.array(self._rtts) * 1e3
        who = ", SIMULATED drives (MuJoCo plant)" if self.opts.drives == "simulated" else ""
        return (f"CAN {self.where}{who}: SYNC round trip median {np.median(r):.2f} ms, p99 {np.percentile(r, 99):.2f} ms, "
                f"max {r.max():.2f} ms over {len(r)} reads; frames out {self.frames_out}, in {self.frames_in}")

    # -- read / write -------------------------------------------------------------------------
    def _objects(self) -> dict[str, np.ndarray]:
        if self.opts.perception == "simulated":
            return self.peer.objects()
        return {"block": np.array(self.opts.block, float), "place_point": np.array(self.opts.place_point, float)}

    def _read(self, t: float, dt: float) -> RobotState:
        o = self.opts
        self._check_fault()
        self._drain()  # nothing from an earlier period may be taken for this one
        self._sync_counter = w.next_sync_counter(self._sync_counter)
        self._send(*w.time_of_day(max(0.0, t)))
        t_sync = time.monotonic()
        self._send(*w.sync(self._sync_counter))
        frames = self._collect(self._all_nodes, "tpdo1", o.sync_timeout_ms / 1e3, f"TPDO1 after SYNC {self._sync_counter}")
        self._rtts.append(time.monotonic() - t_sync)
        pos_vel = {n: self._decode(w.decode_tpdo1, m, n) for n, m in frames.items()}
        q = np.array([pos_vel[n][0] for n in o.joint_nodes])
        qd = np.array([pos_vel[n][1] for n in o.joint_nodes])
        return RobotState(t=t, joint_pos=q, joint_vel=qd, gripper=pos_vel[o.gripper_node][0], objects=self._objects())

    def _write(self, t: float, dt: float, command: JointCommand) -> JointCommand:
        o = self.opts
        self._check_fault()
        q = np.minimum(np.maximum(np.asarray(command.joint_pos, float), self.arm_range[:, 0]), self.arm_range[:, 1])
        g = float(min(max(float(command.gripper), self.finger_range[0]), self.finger_range[1]))
        # Every frame is encoded before any is sent, so a target the wire cannot carry sends nothing.
        # A send the bus refuses midway leaves the drives before it with new targets and the rest with
        # old ones; none acts on that mixed set: drives move toward their latched targets only on
        # SYNC, sent by the next read, and the failed write stops the run first (then pre-operational,
        # where SYNC moves nothing). tests/test_can_backend.py checks that on the simulated chain.
        try:
            frames = [w.rpdo1(n, float(q[i])) for i, n in enumerate(o.joint_nodes)] + [w.rpdo1(o.gripper_node, g)]
        except w.WireError as e:
            raise BackendError(f"CAN {self.where}: command not sent, {e}") from None
        for frame in frames:
            self._send(*frame)
        return JointCommand(np.array([w.quantize(x) for x in q]), w.quantize(g))  # what the drives received
