"""SIMULATED CAN joint drives: the peer that answers the CAN backend when no arm is on the bus.

This is not hardware. It is a set of drive nodes (six joints and the gripper) served by one thread
on a python-can bus, speaking the frames of :mod:`.can_wire` (NMT, SYNC, RPDO1/TPDO1, EMCY,
heartbeat), with the MuJoCo twin as the plant behind them. It runs in lockstep with the master's
loop time: on each SYNC the plant advances, in whole SYNC periods toward the latched targets, to
the time of the master's last TIME frame (so a SYNC that only samples moves nothing), then every
OPERATIONAL drive answers with its TPDO1 (one out of OPERATIONAL, e.g. reset, stays silent and
holds its latched target; the plant moves while any drive is OPERATIONAL).
So a run through the bus is as deterministic as a run on the twin, while every set-point and every
measurement crosses a real python-can bus as a frame (with the wire's micro-unit rounding).

The sim-only scene methods (``set_scene``, ``settle``, ``set_place_point``, ``objects``) act on
the plant directly, as an operator resetting a real cell would; drives on hardware have none.

A frame a drive cannot decode is answered with EMCY 0x8210 (PDO length error) and the drive serves
on. A reading the wire cannot carry (a velocity past the int32 field) is kept in ``errors`` and
answered with EMCY 0x1000 from that node, and no TPDO1 of that SYNC is sent; any other exception
in the serving thread is kept in ``errors`` and answered with EMCY 0x1000 from every node. The plant's time follows the master's TIME back when it goes back (a chain that outlives one run
serves the next), and one SYNC catches up at most ``MAX_CATCH_UP`` periods.

Fault injection for tests: ``silent_nodes`` stop answering SYNC from the ``silent_from_sync``-th
SYNC on (a drive dropping off the bus mid-run; 0 = from the start).
"""

from __future__ import annotations

import dataclasses
import threading

import can
import numpy as np

from . import can_wire as w
from .base import JointCommand
from .mujoco_twin import MujocoTwin

MAX_CATCH_UP = 250  # periods one SYNC may advance the plant by (10 s at 25 Hz); a longer jump in the master's time re-aligns


class SimulatedDriveChain:
    def __init__(
        self,
        profile,
        *,
        interface: str,
        channel: str,
        joint_nodes: list[int],
        gripper_node: int,
        period: float,
        silent_nodes: tuple[int, ...] = (),
        silent_from_sync: int = 0,
    ) -> None:
        self.bus = can.Bus(interface=interface, channel=channel, receive_own_messages=False)
        try:
            # the plant is a twin of its own: the profile's backend table is the CAN master's, not the twin's
            self.plant = MujocoTwin(dataclasses.replace(profile, backend=dataclasses.replace(profile.backend, type="mujoco", options={})))
            self.plant.connect()
            self.plant.activate(None)
        except BaseException:
            self.bus.shutdown()
            raise
        self.joint_nodes = list(joint_nodes)
        self.gripper_node = gripper_node
        self.nodes = [*self.joint_nodes, gripper_node]
        self.period = period
        self.silent = set(silent_nodes)
        self.silent_from_sync = silent_from_sync
        self.syncs = 0
        self.state = {n: w.STATE_PRE_OPERATIONAL for n in self.nodes}
        lo, hi = self.plant.arm_range[:, 0], self.plant.arm_range[:, 1]
        self.range = {n: (lo[i], hi[i]) for i, n in enumerate(self.joint_nodes)}
        self.range[gripper_node] = tuple(self.plant.finger_range)
        self.t = 0.0  # the plant's time [s]
        self.master_t = 0.0  # the master's loop time, from its TIME frames
        self.errors: list[str] = []
        self.frames_in = self.frames_out = 0
        self._lock = threading.RLock()
        self._latch(self.plant._measured_command())
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="sim-can-drives", daemon=True)

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Power on: every node announces itself with a boot-up heartbeat, then serves the bus."""
        self._thread.start()
        for n in self.nodes:
            self._send(*w.heartbeat(n, w.STATE_BOOTUP))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self.bus.shutdown()
        self.plant.disconnect()

    # -- sim-only scene control (the plant, not the drives) -------------------------------------
    def set_scene(self, *args, **kwargs) -> None:
        with self._lock:
            self.plant.set_scene(*args, **kwargs)
            self._latch(self.plant._last_cmd)

    def settle(self, seconds: float) -> None:
        with self._lock:
            self.plant.settle(seconds)

    def set_place_point(self, place_pos: np.ndarray) -> None:
        with self._lock:
            self.plant.set_place_point(place_pos)

    def objects(self) -> dict[str, np.ndarray]:
        """Privileged object positions from the plant: the stand-in for a perception module."""
        with self._lock:
            return self.plant.read(self.t, self.period).objects

    # -- the drives -----------------------------------------------------------------------------
    def _latch(self, cmd: JointCommand) -> None:
        self.target = {n: float(cmd.joint_pos[i]) for i, n in enumerate(self.joint_nodes)}
        self.target[self.gripper_node] = float(cmd.gripper)

    def _send(self, arbitration_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        self.frames_out += 1

    def _serve(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is None:
                continue
            self.frames_in += 1
            if not w.is_drive_frame(msg):
                continue
            with self._lock:
                try:
                    self._handle(msg)
                except w.WireError:
                    _, node = w.kind_of(msg.arbitration_id)
                    if node in self.state:
                        self._send(*w.emcy(node, w.EMCY_PDO_LENGTH))
                except Exception as e:  # keep serving; say so on the bus and keep the reason
                    self.errors.append(f"{type(e).__name__}: {e}")
                    for n in self.nodes:
                        self._send(*w.emcy(n, w.EMCY_GENERIC))

    def _handle(self, msg: can.Message) -> None:
        kind, node = w.kind_of(msg.arbitration_id)
        if kind == "nmt":
            if len(msg.data) != 2:
                return  # not an NMT command; a CANopen node ignores it
            command, target = msg.data[0], msg.data[1]
            for n in self.nodes:
                if target in (0, n):
                    self._nmt(n, command)
        elif kind == "rpdo1" and node in self.state:
            if self.state[node] != w.STATE_OPERATIONAL:
                return  # PDOs are only processed in OPERATIONAL (CiA 301)
            target, _ = w.decode_rpdo1(msg.data)
            lo, hi = self.range[node]
            if not lo - 1e-6 <= target <= hi + 1e-6:
                self._send(*w.emcy(node, w.EMCY_TARGET_OUT_OF_RANGE))
                return  # the drive keeps its previous target
            self.target[node] = target
        elif kind == "time":
            self.master_t = w.decode_time(msg.data)
            if self.master_t < self.t - 1e-9:  # the master's time went back (a new run): follow it, move nothing
                self.t = self.master_t
        elif kind == "sync":
            # each drive acts on SYNC for itself (CiA 301: PDOs only in OPERATIONAL); the plant moves
            # while any is OPERATIONAL, the others holding their latched targets. Until 18 Dec one
            # node out of OPERATIONAL silenced all seven, and the master's error named every node
            if any(self.state[n] == w.STATE_OPERATIONAL for n in self.nodes):
                self._on_sync()

    def _nmt(self, n: int, command: int) -> None:
        if command == w.NMT_START:
            if self.state[n] != w.STATE_OPERATIONAL:  # enabled, a drive holds where it is (see can_wire)
                measured = self.plant._measured_command()
                self.target[n] = float(measured.gripper if n == self.gripper_node else measured.joint_pos[self.joint_nodes.index(n)])
            self.state[n] = w.STATE_OPERATIONAL
        elif command == w.NMT_STOP:
            self.state[n] = w.STATE_STOPPED
        elif command == w.NMT_PRE_OPERATIONAL:
            self.state[n] = w.STATE_PRE_OPERATIONAL
        elif command in (w.NMT_RESET_NODE, w.NMT_RESET_COMMUNICATION):
            self.state[n] = w.STATE_PRE_OPERATIONAL
            self._send(*w.heartbeat(n, w.STATE_BOOTUP))
            return
        else:
            return
        self._send(*w.heartbeat(n, self.state[n]))

    def _on_sync(self) -> None:
        q = np.array([self.target[n] for n in self.joint_nodes])
        cmd = JointCommand(q, self.target[self.gripper_node])
        steps = max(0, int(round((self.master_t - self.t) / self.period)))
        if steps > MAX_CATCH_UP:  # the master's clock jumped: re-align rather than simulate the gap
            self.t, steps = self.master_t - self.period, 1
        for _ in range(steps):
            self.plant.write(self.t, self.period, cmd)
            self.t += self.period
        p = self.plant
        s = p.read(self.t, self.period)
        g_vel = float(p.data.qvel[p.finger_vadr].mean())
        self.syncs += 1
        silent = self.silent if self.syncs > self.silent_from_sync else set()
        readings = {n: (float(s.joint_pos[i]), float(s.joint_vel[i])) for i, n in enumerate(self.joint_nodes)}
        readings[self.gripper_node] = (float(s.gripper), g_vel)
        frames = []
        for n, (pos, vel) in readings.items():  # all encoded before any is sent
            if n in silent or self.state[n] != w.STATE_OPERATIONAL:
                continue
            try:
                frames.append(w.tpdo1(n, pos, vel))
            except w.WireError as e:  # a reading the wire cannot carry: that drive reports a fault
                self.errors.append(f"node {n}: TPDO1 not encodable: {e}")
                self._send(*w.emcy(n, w.EMCY_GENERIC))
                return
        for frame in frames:
            self._send(*frame)
