"""The CAN-bus joint-drive backend over a real python-can bus (the in-process ``virtual`` interface),
answered by the simulated drive chain (MuJoCo plant), plus wire-format and fault tests."""

import dataclasses
import gc
import itertools
import re
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from vias.runtime.backends import BackendError, JointCommand, make_backend
from vias.runtime.backends import can_wire as w
from vias.runtime.backends import gc_guard
from vias.runtime.backends.can_drives import CanDrives
from vias.runtime.config import REPO_ROOT, ProfileError, load_profile
from vias.runtime.recorder import read_scalars

_channels = itertools.count()


def can_profile(**options):
    """ned_can_sim on a channel of its own (virtual buses are shared by name within a process)."""
    prof = load_profile("ned_can_sim")
    opts = {**prof.backend.options, "channel": f"vias-test-{next(_channels)}", **options}
    return dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, options=opts))


@pytest.fixture(autouse=True)
def _gc_guard_released():
    """Every test ends with the gc guard released: a hold left behind would keep full collections
    off for every later test of the process (two tests that stubbed _deactivate did so)."""
    before = gc.get_threshold()
    yield
    leaked = gc_guard.held()
    if leaked:  # put things back, so that one failure does not spread
        gc_guard._owners.clear()
        gc.set_threshold(*(gc_guard._saved or before))
        gc_guard._saved = None
    assert not leaked, "the test left the gc guard held"
    assert gc.get_threshold() == before


@pytest.fixture
def drives():
    b = make_backend(can_profile())
    b.connect()
    b.activate(0)
    yield b
    b.disconnect()


def sniffer(backend):
    return can.Bus(interface="virtual", channel=backend.opts.channel, receive_own_messages=False)


def drain(bus):
    frames = []
    while (m := bus.recv(timeout=0.2)) is not None:
        frames.append(m)
    return frames


# -- the wire ---------------------------------------------------------------------------------
def test_wire_frames_round_trip_and_reject_what_does_not_fit():
    i, d = w.rpdo1(3, -1.2345678)
    assert i == 0x203 and len(d) == 6
    t, cw = w.decode_rpdo1(d)
    assert abs(t + 1.2345678) <= 0.5e-6 and cw == w.CONTROLWORD_ENABLE_OPERATION
    i, d = w.tpdo1(7, 0.0125, -0.5)
    assert i == 0x187 and w.decode_tpdo1(d) == (0.0125, -0.5)
    i, d = w.time_of_day(86_400.0 + 4.64)
    assert i == w.TIME_ID and w.decode_time(d) == pytest.approx(86_404.64)
    assert w.decode_emcy(w.emcy(2, w.EMCY_TARGET_OUT_OF_RANGE)[1])[0] == 0x6320
    assert [w.kind_of(x) for x in (0x000, 0x080, 0x082, 0x100, 0x185, 0x206, 0x701)] == [
        ("nmt", 0), ("sync", 0), ("emcy", 2), ("time", 0), ("tpdo1", 5), ("rpdo1", 6), ("heartbeat", 1)]
    assert [w.next_sync_counter(c) for c in (0, 1, 239, 240)] == [1, 2, 240, 1]
    with pytest.raises(w.WireError, match="does not fit"):
        w.to_wire(3000.0)
    with pytest.raises(w.WireError, match="8 bytes"):
        w.decode_tpdo1(b"\x00" * 6)


# -- lifecycle and the frames on the bus --------------------------------------------------------
def test_lifecycle_boot_up_operational_and_clipped_quantised_write():
    b = make_backend(can_profile())
    assert b.simulated is False and not b.is_connected
    assert b.observation_features["joint_pos"].shape == (6,)  # readable before connect
    bus = sniffer(b)
    try:
        b.connect()
        frames = [(m.arbitration_id, bytes(m.data)) for m in drain(bus)]
    finally:
        bus.shutdown()
    reset = frames.index((w.NMT_ID, bytes([w.NMT_RESET_COMMUNICATION, 0])))  # after the power-on boot-ups
    assert sorted(frames[reset + 1:]) == [(0x700 + n, b"\x00") for n in range(1, 8)]  # every node boots up again
    b.activate(0)
    assert set(b.peer.state.values()) == {w.STATE_OPERATIONAL}
    s = b.read(0.0, 0.04)
    assert s.joint_pos.shape == (6,) and np.all(np.isfinite(s.joint_pos))
    applied = b.write(0.0, 0.04, JointCommand(np.array([10.0, -10.0, 0.1234567891, 0.0, 0.0, 0.0]), 0.5))
    lo, hi = b.arm_range[:, 0], b.arm_range[:, 1]
    assert applied.joint_pos[0] == pytest.approx(hi[0], abs=1e-6) and applied.joint_pos[1] == pytest.approx(lo[1], abs=1e-6)
    assert applied.joint_pos[2] == 0.123457  # what the drive received: micro-radians
    assert applied.gripper == 0.02
    peer = b.peer
    b.disconnect()
    assert not b.is_connected and b.peer is None and not peer._thread.is_alive()
    assert set(peer.state.values()) == {w.STATE_PRE_OPERATIONAL}  # deactivate -> NMT pre-operational


def test_one_tick_is_rpdos_then_time_sync_then_a_tpdo_from_every_node(drives):
    bus = sniffer(drives)
    try:
        q = drives.read(0.0, 0.04).joint_pos + 0.01
        drain(bus)
        applied = drives.write(0.0, 0.04, JointCommand(q, 0.015))
        s = drives.read(0.04, 0.04)
        frames = drain(bus)
    finally:
        bus.shutdown()
    kinds = [w.kind_of(m.arbitration_id) for m in frames]
    assert kinds[:7] == [("rpdo1", n) for n in range(1, 8)]
    assert kinds[7:9] == [("time", 0), ("sync", 0)]
    assert sorted(kinds[9:]) == [("tpdo1", n) for n in range(1, 8)]
    targets = [w.decode_rpdo1(m.data)[0] for m in frames[:7]]
    np.testing.assert_array_equal(targets, [*applied.joint_pos, applied.gripper])
    assert w.decode_time(frames[7].data) == pytest.approx(0.04)
    by_node = {w.kind_of(m.arbitration_id)[1]: w.decode_tpdo1(m.data) for m in frames[9:]}
    np.testing.assert_array_equal([by_node[n][0] for n in range(1, 7)], s.joint_pos)  # the state is what crossed the bus


def test_a_sample_at_the_same_loop_time_moves_nothing(drives):
    q = drives.read(0.0, 0.04).joint_pos
    drives.write(0.0, 0.04, JointCommand(q + 0.05, 0.02))
    a = drives.read(0.04, 0.04)
    b = drives.read(0.04, 0.04)  # e.g. the cell starting a task: sampled again, no time passed
    c = drives.read(0.08, 0.04)
    np.testing.assert_array_equal(a.joint_pos, b.joint_pos)
    assert np.max(np.abs(c.joint_pos - b.joint_pos)) > 1e-4  # one period later it has moved on


def test_the_bus_path_matches_the_twin_open_loop():
    """The same scene and command sequence, once on the twin and once through the bus to the
    simulated drives (whose plant is the twin): only the wire's micro-unit rounding differs."""
    prof = can_profile()
    twin = make_backend(dataclasses.replace(prof, backend=dataclasses.replace(prof.backend, type="mujoco", options={})))
    bus = make_backend(prof)
    q0 = np.array([0.0, -0.35, -0.55, 0.0, -0.65, 0.0])
    for b in (twin, bus):
        b.connect()
        b.activate(0)
        b.set_scene(q0, 0.02, np.array([0.25, 0.0, 0.0125]), np.array([0.22, 0.15, 0.0005]))
    try:
        err = 0.0
        for k in range(50):  # 2 s of a slow joint-space chirp and a gripper close
            q = q0 + 0.3 * np.sin(0.5 * k * 0.04 * np.arange(1, 7))
            g = 0.02 if k < 25 else 0.0
            for b in (twin, bus):
                b.write(k * 0.04, 0.04, JointCommand(q, g))
            st, sb = twin.read((k + 1) * 0.04, 0.04), bus.read((k + 1) * 0.04, 0.04)
            err = max(err, float(np.max(np.abs(st.joint_pos - sb.joint_pos))))
            assert abs(st.gripper - sb.gripper) <= 1e-6
        # the commands are rounded to <= 0.5 urad and the measurements to <= 0.5 urad; measured 8.2e-7
        assert err < 2e-6, err
        assert err > 0.0  # and they are not the same object: the bus path did round
    finally:
        twin.disconnect()
        bus.disconnect()


# -- the garbage collector ----------------------------------------------------------------------
def test_no_full_garbage_collection_runs_while_the_drives_are_active():
    """A full collection traverses the whole heap (166-221 ms in a big-heap process by
    tools/bench_can_gc.py, against the 50 ms SYNC timeout) and stops every thread: between a SYNC and its replies it ended runs on a
    timeout no drive caused. While active, the backend keeps them off; the young generations still
    run; the thresholds come back on deactivate, and after an activation that failed."""
    before = gc.get_threshold()
    full, young = [], []

    def count(phase, info):
        if phase == "start":
            (full if info["generation"] == 2 else young).append(1)

    # enough long-lived containers to start full collections at the default thresholds: CPython runs
    # one only once those promoted since the last exceed a quarter of the heap it left, so the count
    # follows this process's heap (the suite's grows as it runs), half of it at least
    n = max(600_000, len(gc.get_objects()) // 2)

    def survivors():
        return [[i] for i in range(n)]  # lists: the collector tracks them (a dict of atomic values it does not)

    b = make_backend(can_profile())
    b.connect()
    gc.callbacks.append(count)
    try:
        b.activate(0)
        assert gc_guard.held()
        full.clear(), young.clear()  # activation itself collects once, before the drives go OPERATIONAL
        keep = survivors()
        b.read(0.0, 0.04)
        assert full == [] and len(young) > 100
        b.deactivate()
        assert gc.get_threshold() == before and not gc_guard.held()
        del keep
        keep = survivors()  # the same load with the drives down: full collections run again
        assert len(full) >= 1
        del keep

        def refused(*a, **k):
            raise BackendError("stubbed: no OPERATIONAL heartbeat")

        b._nmt_and_wait = refused
        with pytest.raises(BackendError, match="stubbed"):
            b.activate(0)
        assert gc.get_threshold() == before and not gc_guard.held()
    finally:
        gc.callbacks.remove(count)
        b.disconnect()
    assert gc.get_threshold() == before


def test_gc_guard_counts_owners_and_ignores_extra_releases():
    """Two backends hold it; one releasing twice does not end the other's hold."""
    before = gc.get_threshold()
    a, b = object(), object()
    try:
        gc_guard.hold(a)
        gc_guard.hold(b)
        gc_guard.hold(a)  # twice is one hold
        gc_guard.release(a)
        gc_guard.release(a)
        assert gc_guard.held() and gc.get_threshold()[2] > 10**8 and gc.get_threshold()[:2] == before[:2]
        gc_guard.release(b)
        assert not gc_guard.held() and gc.get_threshold() == before
    finally:
        gc_guard.release(a)
        gc_guard.release(b)


def test_an_interrupt_inside_the_gc_guard_leaves_a_state_a_release_undoes(monkeypatch):
    """A Ctrl-C can land between any two steps. Stopped right after the thresholds are put back
    (before the owner leaves the count), a second release still ends the hold."""
    before = gc.get_threshold()
    owner = object()
    real_set = gc.set_threshold
    calls = []

    def interrupt_after(*t):
        real_set(*t)
        calls.append(t)
        if len(calls) == 2:  # the release's restore
            raise KeyboardInterrupt

    monkeypatch.setattr(gc, "set_threshold", interrupt_after)
    gc_guard.hold(owner)
    with pytest.raises(KeyboardInterrupt):
        gc_guard.release(owner)
    assert gc.get_threshold() == before and gc_guard.held()  # restored, still counted
    gc_guard.release(owner)  # the backend's next way out (_shutdown) releases again
    assert not gc_guard.held() and gc.get_threshold() == before and gc_guard._saved is None


# -- faults -----------------------------------------------------------------------------------
def test_a_drive_that_does_not_answer_sync_is_named():
    b = CanDrives(can_profile(sync_timeout_ms=30.0), silent_nodes=(3,))
    b.connect()
    b.activate(0)
    try:
        with pytest.raises(BackendError, match=r"no TPDO1 after SYNC 1 from node\(s\) 3 \(joint_3\) within 30 ms"):
            b.read(0.0, 0.04)
    finally:
        b.disconnect()


def test_a_flooded_bus_is_an_error_within_the_timeout_not_an_endless_wait():
    """Traffic that never pauses must not stretch the SYNC timeout: the receive paths used to check
    their deadline only when the queue ran dry, so a read waited for as long as the flood lasted
    (found by a review). A flood of unrelated 11-bit frames is hard to keep ahead of the reader on
    an in-process bus, so the real bus's ``recv`` is wrapped: the frames queued on it come first,
    and when none is queued it hands out another device's frame, for 6 s, then stops (so the old
    code ends too, and fails on the time)."""
    import time

    b = CanDrives(can_profile(sync_timeout_ms=30.0), silent_nodes=(3,))
    b.connect()
    b.activate(0)
    real_recv, end = b.bus.recv, time.monotonic() + 6.0
    other = can.Message(arbitration_id=0x7E5, data=bytes(8), is_extended_id=False)  # no drive's frame

    def busy_recv(timeout=None):
        if time.monotonic() >= end:
            return real_recv(timeout=timeout)
        return real_recv(timeout=0.0) or other

    b.bus.recv = busy_recv
    t0 = time.monotonic()
    try:
        with pytest.raises(BackendError, match=r"frames kept arriving for 30 ms .* the bus is too busy for this period"):
            b.read(0.0, 0.04)
        elapsed = time.monotonic() - t0
        end = 0.0  # the bus quiet again: the drives answer, except the silent node 3, within the timeout
        with pytest.raises(BackendError, match=r"no TPDO1 after SYNC 1 from node\(s\) 3 \(joint_3\) within 30 ms"):
            b.read(0.0, 0.04)
    finally:
        b.disconnect()
    assert elapsed < 3.0, elapsed  # 30 ms plus a loaded machine's slack; the old code took the flood's 6 s


def test_a_write_cut_off_midway_moves_no_drive(drives, monkeypatch):
    """If the bus refuses a frame halfway through a write, the drives before it have latched new
    targets and the rest old ones. None acts on that mixed set: a drive moves toward its target
    only on SYNC, which the backend sends only in read, and deactivating after the failed write
    sends none (checked here). That the run then reads no more rests on NedCell.step writing before
    it reads, so the exception leaves it first; this test does not drive the loop."""
    import time as _time

    chain = drives.peer
    state = drives.read(0.0, 0.04)
    drives.write(0.0, 0.04, JointCommand(state.joint_pos, state.gripper))
    drives.read(0.04, 0.04)
    syncs, q0 = chain.syncs, chain.plant.read(0.0, 0.04).joint_pos.copy()
    real_send, sent = drives._send, []

    def send(arbitration_id, data):
        kind, _ = w.kind_of(arbitration_id)
        if kind == "rpdo1" and len([k for k in sent if k == "rpdo1"]) == 3:
            raise BackendError("CAN send on test failed: transmit buffer full")
        sent.append(kind)
        real_send(arbitration_id, data)

    monkeypatch.setattr(drives, "_send", send)
    target = state.joint_pos + 0.2
    with pytest.raises(BackendError, match="transmit buffer full"):
        drives.write(0.08, 0.04, JointCommand(target, state.gripper))
    assert sent == ["rpdo1"] * 3  # three drives got the new target, four did not
    monkeypatch.setattr(drives, "_send", real_send)
    deadline = _time.monotonic() + 2.0
    while _time.monotonic() < deadline and chain.target[drives.opts.joint_nodes[2]] != pytest.approx(target[2], abs=1e-5):
        _time.sleep(0.01)
    assert [chain.target[n] for n in drives.opts.joint_nodes[:3]] == pytest.approx(target[:3], abs=1e-5)
    drives.deactivate()
    _time.sleep(0.1)
    assert chain.syncs == syncs  # no SYNC after the cut-off write
    np.testing.assert_array_equal(chain.plant.read(0.0, 0.04).joint_pos, q0)  # so no joint moved


def test_an_emcy_from_a_drive_stops_with_its_meaning_until_reactivated(drives):
    bus = sniffer(drives)
    try:
        i, d = w.rpdo1(2, 9.0)  # beyond joint_2's range: a drive refuses it (the backend itself would have clipped)
        bus.send(can.Message(arbitration_id=i, data=d, is_extended_id=False))
        msg = r"node 2 \(joint_2\) sent EMCY 0x6320 \(target outside the drive's range\)"
        with pytest.raises(BackendError, match=msg):
            for k in range(3):  # the EMCY is there by the next read at the latest; never silently drained
                drives.read(0.04 * k, 0.04)
        with pytest.raises(BackendError, match=msg):  # remembered: no command goes out to a faulted chain
            drives.write(0.12, 0.04, JointCommand(np.zeros(6), 0.02))
        with pytest.raises(BackendError, match=msg):
            drives.read(0.12, 0.04)
        drives.deactivate()
        drives.activate(0)
        assert drives.read(0.12, 0.04).joint_pos.shape == (6,)
    finally:
        bus.shutdown()


def test_emcy_no_error_error_frames_and_bad_frames(drives):
    bus = sniffer(drives)
    try:
        bus.send(can.Message(arbitration_id=0x082, data=w.emcy(2, w.EMCY_NO_ERROR)[1], is_extended_id=False))  # "fault cleared"
        bus.send(can.Message(arbitration_id=0x084, is_error_frame=True, data=b"\x00" * 8, is_extended_id=False))  # a bus error, not node 4
        bus.send(can.Message(arbitration_id=0x182, data=b"\x00", is_remote_frame=True, is_extended_id=False))
        assert drives.read(0.0, 0.04).joint_pos.shape == (6,)  # none of those is a drive fault
        bus.send(can.Message(arbitration_id=0x205, data=b"\x00\x00", is_extended_id=False))  # an RPDO1 of the wrong length
        with pytest.raises(BackendError, match=r"node 5 \(joint_5\) sent EMCY 0x8210 \(PDO not processed: length error\)"):
            for k in range(3):
                drives.read(0.04 * k, 0.04)
        assert drives.peer.errors == []  # the drive refused the frame and served on
        bus.send(can.Message(arbitration_id=0x083, data=b"\x01\x02", is_extended_id=False))  # a 2-byte EMCY does not decode
        drives._fault = None
        with pytest.raises(BackendError, match=r"bad frame 0x083 from node 3 \(joint_3\): EMCY must carry 8 bytes"):
            drives.read(0.04, 0.04)
    finally:
        bus.shutdown()


def test_no_drives_on_the_bus_is_one_clear_line(tmp_path):
    prof = tmp_path / "can_hw.toml"
    prof.write_text('extends = "ned_can_sim"\n[backend.options]\ndrives = "hardware"\nperception = "static"\n'
                    'channel = "vias-test-nobody"\nboot_timeout_ms = 100.0\n[task]\nstart = "home"\n')
    r = subprocess.run([sys.executable, "-m", "vias.runtime.cli", "--profile", str(prof), "--no-log"],
                       capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert lines[-1] == ("vias-runtime: error: CAN virtual:vias-test-nobody: no boot-up from node(s) 1 (joint_1), 2 (joint_2), "
                         "3 (joint_3), 4 (joint_4), 5 (joint_5), 6 (joint_6), 7 (gripper) within 100 ms")


def test_the_can_backend_needs_a_whole_millisecond_period():
    prof = can_profile()
    prof = dataclasses.replace(prof, rates=dataclasses.replace(prof.rates, ctrl_dt=0.0405, sim_dt=0.0005))
    with pytest.raises(ProfileError, match=r"'rates.ctrl_dt' must be a whole number of milliseconds"):
        make_backend(prof)


@pytest.mark.parametrize(
    "options, needle",
    [
        ({"bogus": 1}, "unknown field 'backend.options.bogus'"),
        ({"drives": "maybe"}, "'backend.options.drives' must be one of hardware, simulated"),
        ({"drives": "hardware", "perception": "simulated"}, "perception' = 'simulated' needs backend.options.drives = 'simulated'"),
        ({"joint_nodes": [1, 2, 3, 4, 5, 7]}, "must be distinct node ids"),
        ({"sync_timeout_ms": "fast"}, "'backend.options.sync_timeout_ms' must be a number"),
        ({"block": [0.25]}, "'backend.options.block' must list 3 finite numbers (x, y, z), got [0.25]"),
        ({"place_point": [0.2, 0.1]}, "'backend.options.place_point' must list 3 finite numbers"),
        ({"place_point": [0.2, 0.1, float("nan")]}, "'backend.options.place_point[2]' must be a finite number, got nan"),
        ({"bitrate": -5}, "'backend.options.bitrate' must be positive, got -5"),
        ({"sync_timeout_ms": 1e13}, "'backend.options.sync_timeout_ms' must be in (0, 60000] ms, got 10000000000000.0"),  # was an OverflowError
        ({"boot_timeout_ms": 0}, "'backend.options.boot_timeout_ms' must be in (0, 60000] ms, got 0"),
        # ned_can_sim starts with a scene reset: the block moves, a static block would not
        ({"perception": "static"}, "'backend.options.perception' = 'static' cannot follow a scene reset"),
    ],
)
def test_bad_options_fail_before_any_bus_is_opened(options, needle):
    with pytest.raises(ProfileError, match=re.escape(needle)) as e:
        make_backend(can_profile(**options))
    assert "\n" not in str(e.value) and "ned_can_sim.toml" in str(e.value)


# -- the runtime over the bus ---------------------------------------------------------------
def _episode(tmp_path, name, profile=None, **run_kw):
    from vias.runtime.loop import run

    prof = profile or can_profile()
    return run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / f"{name}.rrd"), **run_kw)


def test_runtime_over_can_is_paced_deterministic_and_does_what_the_twin_does(tmp_path):
    a = _episode(tmp_path, "a")
    b = _episode(tmp_path, "b")
    twin = _episode(tmp_path, "twin", load_profile("ned_sim"))
    assert a.backend == "can" and a.backend_is_hw and a.ticks > 0
    assert a.real_time_factor < 1.2  # paced to the monotonic clock, as on hardware (it cannot run faster)
    assert isinstance(a.deadline_misses, int) and "deadline misses" in a.format()
    for e in ("joints/position", "joints/command", "policy/action", "block/position"):
        ta, va = read_scalars(tmp_path / "a.rrd", e)
        tb, vb = read_scalars(tmp_path / "b.rrd", e)
        np.testing.assert_array_equal(ta, tb)
        np.testing.assert_array_equal(va, vb)  # lockstep drives: bit-identical through the bus
    # the command logged is the one the drives received: whole micro-radians after the wire's rounding
    _, cmd = read_scalars(tmp_path / "a.rrd", "joints/command")
    np.testing.assert_array_equal(cmd, np.round(cmd * 1e6) / 1e6)
    _, twin_cmd = read_scalars(tmp_path / "twin.rrd", "joints/command")
    assert np.any(twin_cmd != np.round(twin_cmd * 1e6) / 1e6)  # the twin applies set-points unrounded
    # the same skills, with the same outcomes, as on the twin. Not the same tick counts: the wire
    # rounds joints to micro-units, and contact amplifies that (measured 17 Dec: 3e-4 rad apart by
    # the end of Grab; Put took 66 ticks over the bus, 68 on the twin; the twin alone, its readings
    # rounded to 1e-6 rad, changed the tick count of 6 of 18 task episodes by one)
    assert [(o.task, o.success) for o in a.outcomes] == [(o.task, o.success) for o in twin.outcomes]
    assert [o.task for o in a.outcomes] == ["grab", "put"]
    # the link is logged tick by tick and summarised (wall-clock figures: logged, never compared)
    ticks, rtt = read_scalars(tmp_path / "a.rrd", "backend/sync_round_trip_ms")
    assert len(ticks) == a.ticks and np.all((rtt > 0) & (rtt < 50.0))  # every read answered within sync_timeout_ms
    _, frames_out = read_scalars(tmp_path / "a.rrd", "backend/frames_out")
    steps = np.diff(frames_out.ravel())
    # per tick 7 RPDO1 + TIME + SYNC; where Put begins, one more TIME + SYNC samples the state
    assert sorted(set(steps)) == [9.0, 11.0] and list(steps).count(11.0) == 1
    assert a.link.startswith("CAN virtual:") and "SIMULATED drives (MuJoCo plant)" in a.link and f"over {a.ticks + 2} reads" in a.link  # a read per tick, and one where each task begins and "link" in a.format()
    assert twin.link is None


def test_a_drive_lost_mid_run_stops_the_loop_and_keeps_the_log(tmp_path, monkeypatch):
    import vias.runtime.cell as cell_mod
    from rerun.chunk import RrdReader

    from vias.runtime.backends.can_sim_drives import SimulatedDriveChain

    left_in = []
    close = SimulatedDriveChain.close
    monkeypatch.setattr(SimulatedDriveChain, "close", lambda self: (left_in.append(dict(self.state)), close(self)))
    monkeypatch.setattr(cell_mod, "make_backend", lambda p: CanDrives(p, silent_nodes=(4,), silent_from_sync=20))
    with pytest.raises(BackendError, match=r"node\(s\) 4 \(joint_4\)"):
        _episode(tmp_path, "lost")
    assert left_in == [{n: w.STATE_PRE_OPERATIONAL for n in range(1, 8)}]  # the drives were taken out of OPERATIONAL
    entities = {c.entity_path for c in RrdReader(str(tmp_path / "lost.rrd")).stream()}
    assert "/events/error" in entities
    ticks, q = read_scalars(tmp_path / "lost.rrd", "joints/position")
    assert len(ticks) == 19 and np.all(np.isfinite(q))  # every tick before the loss, flushed at close


def test_real_drives_cannot_reset_the_scene_and_say_so(tmp_path):
    """drives = "hardware" with start = "reset" is refused with the profile, before any bus is opened.
    Should a cell still be asked for a scene reset, drives already running on the bus (here the
    simulated chain, started on its own, as powered drives would be) are found, but a hardware cell
    has no software scene reset: one clear line instead of a traceback, the drives left disabled."""
    from vias.runtime.backends.can_sim_drives import SimulatedDriveChain
    from vias.runtime.cell import NedCell

    with pytest.raises(ProfileError, match="'task.start' = 'reset' needs backend.options.drives = 'simulated'"):
        make_backend(can_profile(drives="hardware", perception="static"))
    prof = _homing_profile(can_profile(drives="hardware", perception="static"))
    chain = SimulatedDriveChain(prof, interface="virtual", channel=prof.backend.options["channel"],
                                joint_nodes=[1, 2, 3, 4, 5, 6], gripper_node=7, period=0.04)
    chain.start()
    try:
        cell = NedCell(prof)
        assert not hasattr(cell.backend, "set_scene")  # only the simulated chain offers a scene reset
        cell.open(0)
        with pytest.raises(BackendError, match="cannot reset the scene to a task state"):
            cell.reset("grab", np.random.default_rng(0))
        cell.close()
        assert chain.state == {n: w.STATE_PRE_OPERATIONAL for n in range(1, 8)}  # left disabled
    finally:
        chain.close()


def _homing_profile(prof, **task):
    return dataclasses.replace(prof, task=dataclasses.replace(prof.task, start="home", sequence=["grab"], **task))


def test_homing_start_on_the_twin_moves_home_then_the_policy_grabs(tmp_path):
    """task.start = "home": no scene reset; the arm is driven home through the controller (from the
    model's zero pose here) and Grab runs from there on the block where it lies."""
    from vias.runtime.cell import HOME_TOL, NedCell
    from vias.runtime.loop import run

    prof = _homing_profile(load_profile("ned_sim"))
    s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "home.rrd"))
    q_home = NedCell(prof).q_home
    _, q = read_scalars(tmp_path / "home.rrd", "joints/position")
    grab_ticks = s.outcomes[0].ticks
    homing = len(q) - grab_ticks
    # one tick after the zero pose (gravity sag and the jerk-limited start: a few mrad), far from home
    assert np.max(np.abs(q[0])) < 0.01 and np.max(np.abs(q[0] - q_home)) > 0.3
    assert np.max(np.abs(q[homing - 1] - q_home)) < HOME_TOL  # and Grab began at home
    assert s.outcomes[0].success and not s.faults


def test_homing_over_the_bus_with_static_perception(tmp_path):
    """drives = "hardware" (the simulated chain started on its own stands in for powered drives),
    perception static, start = "home": the run homes and executes Grab through the bus. The static
    perception never sees the block rise, so Grab cannot succeed: that needs a perception module."""
    from vias.runtime.backends.can_sim_drives import SimulatedDriveChain
    from vias.runtime.loop import run

    from vias.runtime.cell import HOME_TOL, NedCell

    prof = _homing_profile(can_profile(drives="hardware", perception="static"), max_ticks=15)
    chain = SimulatedDriveChain(prof, interface="virtual", channel=prof.backend.options["channel"],
                                joint_nodes=[1, 2, 3, 4, 5, 6], gripper_node=7, period=0.04)
    chain.start()
    try:
        s = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "hw_home.rrd"))
        q_plant = chain.plant.data.qpos[chain.plant.arm_qadr].copy()
        again = run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "hw_home2.rrd"))  # the same drives, a new run from t = 0
    finally:
        chain.close()
    assert s.backend_is_hw and not s.outcomes[0].success and s.outcomes[0].ticks == 15
    assert again.outcomes[0].ticks == 15 and again.ticks > 15  # it homed again (the drives follow the new run's time) and ran Grab
    _, q = read_scalars(tmp_path / "hw_home.rrd", "joints/position")
    assert np.max(np.abs(q[len(q) - 15 - 1] - NedCell(prof).q_home)) < HOME_TOL  # Grab began at home
    _, block = read_scalars(tmp_path / "hw_home.rrd", "block/position")
    np.testing.assert_array_equal(block, np.tile([0.25, 0.0, 0.0125], (len(block), 1)))  # the static positions
    _, q = read_scalars(tmp_path / "hw_home.rrd", "joints/position")
    np.testing.assert_allclose(q[-1], q_plant, atol=1e-6)  # what was logged is the plant behind the bus, to the wire's rounding
    assert np.max(np.abs(q_plant)) > 0.3  # which moved home from its zero pose


def test_homing_that_cannot_arrive_stops_with_a_clear_error(tmp_path):
    from vias.runtime.loop import run

    prof = _homing_profile(load_profile("ned_sim"), home_ticks=3)
    with pytest.raises(BackendError, match=r"homing: the arm is not at the home pose after 3 ticks"):
        run(prof, seed=0, episodes=1, rrd_path=str(tmp_path / "nohome.rrd"))


def test_task_start_is_validated(tmp_path):
    p = tmp_path / "bad_start.toml"
    p.write_text('extends = "ned_sim"\n[task]\nstart = "teleport"\n')
    with pytest.raises(ProfileError, match=r"field 'task.start' must be one of reset, home, got 'teleport'"):
        load_profile(str(p))


def test_a_missing_driver_library_is_one_clear_error(monkeypatch):
    """Without the hw extra, selecting the CAN backend names the missing package instead of a traceback."""
    monkeypatch.setitem(sys.modules, "can", None)  # import can -> ImportError
    monkeypatch.delitem(sys.modules, "vias.runtime.backends.can_drives", raising=False)
    with pytest.raises(BackendError, match=r"backend 'can' needs the Python module 'can', which is not installed"):
        make_backend(load_profile("ned_can_sim"))


def test_a_drive_entering_operational_holds_where_it_is_not_at_a_stale_target():
    """A target latched in one session (sent, never synced) must not move the arm after the next
    activation: the drive takes its actual position as its target when it is enabled."""
    b = make_backend(can_profile())
    b.connect()
    try:
        b.activate(0)
        q0 = b.read(0.0, 0.04).joint_pos
        b.write(0.04, 0.04, JointCommand(q0 + 0.3, 0.0))  # latched by the drives, no SYNC follows
        b.deactivate()
        b.activate(0)
        q1 = b.read(0.08, 0.04).joint_pos  # the first SYNC after the activation
        # it used to move toward the stale target: 0.240 rad in one period; now 4.1 mrad, the servo
        # settling under gravity onto its new target (a throwaway probe of both versions, 17 Dec)
        assert np.max(np.abs(q1 - q0)) < 5e-3
    finally:
        b.disconnect()


def test_a_failed_activation_takes_the_enabled_drives_back_out_of_operational():
    b = make_backend(can_profile())
    b.connect()
    try:
        peer = b.peer
        real_nmt = peer._nmt

        def deaf_node_3(n, command):  # node 3 never switches on, so its heartbeat never says OPERATIONAL
            if not (n == 3 and command == w.NMT_START):
                real_nmt(n, command)

        peer._nmt = deaf_node_3
        with pytest.raises(BackendError, match="OPERATIONAL"):
            b.activate(0)
        assert not b.is_active
        assert set(peer.state.values()) == {w.STATE_PRE_OPERATIONAL}  # the other six were left OPERATIONAL before
    finally:
        b.disconnect()
    assert not b.is_connected and not peer._thread.is_alive()


def test_a_command_that_does_not_fit_the_wire_sends_nothing(drives):
    bus = sniffer(drives)
    try:
        q = drives.read(0.0, 0.04).joint_pos
        drain(bus)
        with pytest.raises(BackendError, match="command not sent"):
            drives.write(0.04, 0.04, JointCommand(q, float("nan")))
        assert drain(bus) == []  # no drive got a new target while another kept its old one
    finally:
        bus.shutdown()
    with pytest.raises(w.WireError):
        w.to_wire(float("inf"))


def test_disconnect_closes_the_link_even_if_deactivating_is_interrupted():
    b = make_backend(can_profile())
    b.connect()
    b.activate(0)
    peer = b.peer

    def interrupted():
        raise KeyboardInterrupt  # e.g. a second Ctrl-C while waiting for the heartbeats

    b._take_drives_down = interrupted  # the real _deactivate around it: the gc guard is released all the same
    with pytest.raises(KeyboardInterrupt):
        b.disconnect()
    assert not b.is_connected and not b.is_active and b.bus is None and not peer._thread.is_alive()
    assert not gc_guard.held()


def test_wire_byte_layout_is_the_documented_little_endian_one():
    """The frames' bytes as can_wire's table documents them, written out by hand (little-endian,
    int32 micro-units, TIME as u32 ms after midnight then u16 days, fields in table order), so a
    change of layout that both bus ends would share still fails here."""
    # RPDO1 node 3: target 0.5 rad = 500,000 urad = 0x0007A120, then controlword 0x000F
    assert w.rpdo1(3, 0.5) == (0x203, bytes([0x20, 0xA1, 0x07, 0x00, 0x0F, 0x00]))
    # a negative target: -1 rad = -1,000,000 = 0xFFF0BDC0 (two's complement)
    assert w.rpdo1(1, -1.0) == (0x201, bytes([0xC0, 0xBD, 0xF0, 0xFF, 0x0F, 0x00]))
    # TPDO1 node 5: position -1 rad, then velocity 0.25 rad/s = 250,000 = 0x0003D090
    assert w.tpdo1(5, -1.0, 0.25) == (0x185, bytes([0xC0, 0xBD, 0xF0, 0xFF, 0x90, 0xD0, 0x03, 0x00]))
    # TIME: one day and 4.64 s = 4,640 ms = 0x00001220 after midnight, day 1
    assert w.time_of_day(86_400.0 + 4.64) == (0x100, bytes([0x20, 0x12, 0x00, 0x00, 0x01, 0x00]))
    # EMCY node 2: code 0x6320, error register 0x01, five zero bytes
    assert w.emcy(2, w.EMCY_TARGET_OUT_OF_RANGE) == (0x082, bytes([0x20, 0x63, 0x01, 0, 0, 0, 0, 0]))
    # and hand-written bytes decode to what the layout says they carry
    assert w.decode_rpdo1(bytes([0x40, 0x42, 0x0F, 0x00, 0x0F, 0x00])) == (1.0, 0x000F)  # 1,000,000 urad
    assert w.decode_rpdo1(bytes([0x98, 0x3A, 0x00, 0x00, 0x06, 0x00])) == (0.015, 0x0006)  # 15,000 um; controlword 6
    assert w.decode_tpdo1(bytes([0x01, 0x00, 0x00, 0x00, 0xFF, 0xFF, 0xFF, 0xFF])) == (1e-6, -1e-6)
    assert w.decode_tpdo1(bytes([0x60, 0x79, 0xFE, 0xFF, 0xA0, 0x86, 0x01, 0x00])) == (-0.1, 0.1)  # -/+100,000
    assert w.decode_time(bytes([0x28, 0x00, 0x00, 0x00, 0x00, 0x00])) == 0.04  # 40 ms, day 0
    assert w.decode_time(bytes([0x18, 0x58, 0x26, 0x05, 0x02, 0x00])) == 2 * 86_400.0 + 86_399.0  # 86,399,000 = 0x05265818 ms, day 2


# -- from a review of the hardware side (18 Dec) -------------------------------------------------
def _ignoring_pre_operational(monkeypatch, node, times):
    """Make ``node`` of the simulated chain ignore the first ``times`` NMT pre-operational commands."""
    from vias.runtime.backends.can_sim_drives import SimulatedDriveChain

    real, ignored = SimulatedDriveChain._nmt, []

    def nmt(self, n, command):
        if n == node and command == w.NMT_PRE_OPERATIONAL and len(ignored) < times:
            ignored.append(command)
            return
        real(self, n, command)

    monkeypatch.setattr(SimulatedDriveChain, "_nmt", nmt)
    return ignored


def test_a_drive_that_stays_operational_at_shutdown_is_named_and_the_bus_still_closes(monkeypatch):
    """A node that never confirmed pre-operational was passed over in silence: the run ended as if
    every drive had stopped exchanging PDOs."""
    _ignoring_pre_operational(monkeypatch, 3, times=99)
    b = make_backend(can_profile(boot_timeout_ms=200.0))
    b.connect()
    b.activate(0)
    peer = b.peer
    with pytest.raises(BackendError, match=r"node\(s\) 3 \(joint_3\) did not confirm PRE-OPERATIONAL within 200 ms, "
                                          r"sent to all and then to each"):
        b.disconnect()
    assert not b.is_connected and b.bus is None and not peer._thread.is_alive()  # closed all the same
    assert peer.state[3] == w.STATE_OPERATIONAL and peer.state[4] == w.STATE_PRE_OPERATIONAL


def test_a_drive_that_missed_the_broadcast_is_sent_pre_operational_again_addressed_to_it(monkeypatch):
    ignored = _ignoring_pre_operational(monkeypatch, 5, times=1)
    b = make_backend(can_profile(boot_timeout_ms=200.0))
    b.connect()
    b.activate(0)
    peer = b.peer
    bus = sniffer(b)
    try:
        b.disconnect()  # no error: the second, addressed command was obeyed
        frames = [(m.arbitration_id, bytes(m.data)) for m in drain(bus)]
    finally:
        bus.shutdown()
    assert ignored == [w.NMT_PRE_OPERATIONAL] and set(peer.state.values()) == {w.STATE_PRE_OPERATIONAL}
    nmts = [d for i, d in frames if i == w.NMT_ID]
    assert nmts == [bytes([w.NMT_PRE_OPERATIONAL, 0]), bytes([w.NMT_PRE_OPERATIONAL, 5])]


def test_a_drive_left_operational_at_the_end_of_a_run_is_the_runs_error_with_its_summary(tmp_path, monkeypatch):
    from rerun.chunk import RrdReader

    _ignoring_pre_operational(monkeypatch, 2, times=99)
    with pytest.raises(BackendError, match=r"node\(s\) 2 \(joint_2\) did not confirm PRE-OPERATIONAL") as e:
        _episode(tmp_path, "stuck", can_profile(boot_timeout_ms=200.0))
    s = e.value.run_summary  # the CLI prints it before the error line
    assert s.ticks > 0 and s.outcomes and s.error.startswith("taking the drives down failed: ")
    assert "stopped by      taking the drives down failed" in s.format()
    assert "/events/error" in {c.entity_path for c in RrdReader(str(tmp_path / "stuck.rrd")).stream()}


def test_an_error_frame_does_not_end_the_clearing_of_the_receive_queue(drives):
    """The clearing before SYNC stopped at the first frame that was not drive traffic, so an older
    TPDO1 queued behind a CAN error frame was taken for this period's reading."""
    fresh = drives.read(0.0, 0.04).gripper
    bus = sniffer(drives)
    try:
        bus.send(can.Message(arbitration_id=0x001, is_error_frame=True, data=b"\x00" * 8, is_extended_id=False))
        stale_id, stale = w.tpdo1(7, 0.0123, 0.0)
        bus.send(can.Message(arbitration_id=stale_id, data=stale, is_extended_id=False))
        got = drives.read(0.0, 0.04).gripper  # the same loop time: the plant did not move
    finally:
        bus.shutdown()
    assert got == fresh != 0.0123


def test_a_drive_that_reboots_mid_run_is_named():
    b = make_backend(can_profile())
    b.connect()
    b.activate(0)
    bus = sniffer(b)
    try:
        b.read(0.0, 0.04)
        bus.send(can.Message(arbitration_id=w.NMT_ID, data=w.nmt(w.NMT_RESET_NODE, 3)[1], is_extended_id=False))
        time.sleep(0.2)  # the boot-up heartbeat is on its way
        with pytest.raises(BackendError, match=r"node 3 \(joint_3\) booted up again \(it rebooted\): it left OPERATIONAL"):
            b.read(0.04, 0.04)
        with pytest.raises(BackendError, match="it left OPERATIONAL"):  # remembered until the next activate
            b.write(0.04, 0.04, JointCommand(np.zeros(6), 0.0))
        b.activate(0)  # NMT start brings it back
        assert b.read(0.08, 0.04).joint_pos.shape == (6,)
    finally:
        bus.shutdown()
        b.disconnect()


def test_one_drive_out_of_operational_leaves_the_others_answering_sync(drives):
    """The simulated chain answered SYNC only when all seven nodes were OPERATIONAL, so one node
    out of it made the master name every node."""
    peer = drives.peer
    with peer._lock:
        peer.state[6] = w.STATE_PRE_OPERATIONAL  # as after a reset, without its heartbeat
    with pytest.raises(BackendError, match=r"no TPDO1 after SYNC \d+ from node\(s\) 6 \(joint_6\) within"):
        drives.read(0.0, 0.04)


def test_a_reading_the_wire_cannot_carry_is_an_emcy_from_that_drive(drives):
    peer = drives.peer
    drives.read(0.0, 0.04)
    with peer._lock:
        peer.plant.data.qvel[peer.plant.arm_vadr[2]] = 5000.0  # joint_3: past the int32 micro-rad/s field
        peer.plant.write = lambda t, dt, cmd: None  # keep it there through the step
    with pytest.raises(BackendError, match=r"node 3 \(joint_3\) sent EMCY 0x1000"):
        drives.read(0.04, 0.04)
    assert peer.errors and peer.errors[0].startswith("node 3: TPDO1 not encodable")


def test_emcys_queued_at_shutdown_do_not_hide_the_drives_confirmations(drives):
    """Each EMCY read while waiting for the pre-operational heartbeats ended that round: two queued
    EMCYs (several drives reporting one undervoltage) made a clean shutdown report all seven drives
    as perhaps still OPERATIONAL, their heartbeats unread behind the EMCYs (a review, 18 Dec)."""
    peer = drives.peer
    bus = sniffer(drives)
    try:
        for n in (1, 2):
            i, d = w.emcy(n, w.EMCY_GENERIC)
            bus.send(can.Message(arbitration_id=i, data=d, is_extended_id=False))
        time.sleep(0.05)
        drives.disconnect()  # no error: every node confirmed
    finally:
        bus.shutdown()
    assert set(peer.state.values()) == {w.STATE_PRE_OPERATIONAL}


def test_a_ctrl_c_while_the_drives_confirm_pre_operational_is_an_interrupted_run(tmp_path, monkeypatch):
    """It escaped run() as a KeyboardInterrupt, and the CLI then said the run was stopped while
    starting, before anything was sent."""
    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(CanDrives, "_take_drives_down", interrupted)
    s = _episode(tmp_path, "ctrl_c_down")
    assert s.interrupted == "Ctrl-C" and s.ticks > 0
    assert any("taking the drives down was interrupted" in w for w in s.warnings)


def test_bench_can_gc_runs_and_the_guard_row_has_no_full_collection():
    """The benchmark behind the README's garbage-collector figures still runs (a short session)."""
    out = subprocess.run([sys.executable, str(REPO_ROOT / "tools" / "bench_can_gc.py"), "--ticks", "20", "--heap", "50000",
                          "--modes", "guard", "none"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    rows = {line.split()[0]: line.split() for line in out.stdout.splitlines() if line.split() and line.split()[0] in ("guard", "none")}
    assert set(rows) == {"guard", "none"}, out.stdout
    assert rows["guard"][1] == "0" and "all 20 ticks" in " ".join(rows["guard"]), out.stdout
