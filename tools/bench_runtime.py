#!/usr/bin/env python
"""Runtime benchmark: per-tick cost split, real-time factor, and ratios, in one run.

    .venv/bin/python tools/bench_runtime.py [--episodes 6] [--profile ned_sim] [--physics-variants]
                                            [--loop-only] [--json FIGURES.json]

Prints
- the median and mean cost per control tick of each stage (physics, IK, Ruckig, policy, safety,
  task/observation, logging) with Rerun logging on and camera rendering off, and the camera
  render cost separately;
- the real-time factor at the profile's ctrl_dt;
- the tick cost against a bare ``mj_step`` loop doing the same physics (n_substeps per tick);
- a step of the Gymnasium training environment (the same controller and task code, no logging);
- physics alone on the run's own states (the twin's write replayed from recorded full physics
  states, checked to reproduce the run bit for bit), at the profile's rate and at half of it: the
  floor under the median tick that no change outside the physics can remove;
- ONNX Runtime policy inference against torch eager on the same network;
- warm-started IK: median time and convergence rate on reachable targets.

Targets (issue 2): median tick <= 0.4 ms with logging (>= 100x real time at 25 Hz); IK <= 150 us
median and >= 99 % convergence; policy inference <= 0.4x torch eager.

``--loop-only`` stops after the loop, bare-physics and env figures; ``--json`` also writes the
figures to a file. ``tools/bench_compare.py`` uses both to time two revisions in interleaved
rounds, because this machine's speed drifts too much for figures taken at different times.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np


def median_us(xs) -> float:
    return float(np.median(xs) * 1e6) if len(xs) else float("nan")


def bench_loop(profile, episodes: int, seed: int) -> dict:
    from vias.runtime.controller import Stopwatch
    from vias.runtime.loop import run

    prof = dataclasses.replace(profile, logging=dataclasses.replace(profile.logging, camera_hz=0.0))
    sw = Stopwatch(True)
    with tempfile.TemporaryDirectory() as tmp:
        s = run(prof, seed=seed, episodes=episodes, rrd_path=str(Path(tmp) / "bench.rrd"), stopwatch=sw)
        from vias.runtime.recorder import read_scalars

        _, it = read_scalars(Path(tmp) / "bench.rrd", "ik/iterations")
        ik_iters = it[it > 0].ravel()
    stages = {}
    # the laps are those of policy ticks only (hand-over holds and homing are not timed), so the
    # means divide by the policy ticks; s.ticks counts the untimed ticks too (about 7 % more on
    # ned_sim), which made every mean that much low
    policy_ticks = len(sw.tick_starts)
    for name in ("physics", "ik", "ruckig", "policy", "safety", "task", "logging"):
        xs = np.asarray(sw.samples.get(name, []))
        # several laps of one name may fall in one tick (safety); sum per tick
        per_tick = xs.sum() / max(1, policy_ticks)
        stages[name] = (median_us(xs), per_tick * 1e6, len(xs))
    # whole policy ticks, start to start (the few gaps that span an episode reset or a hand-over hold
    # are outliers the median ignores)
    tick_med = median_us(np.diff(sw.tick_starts))
    return {"summary": s, "stages": stages, "tick_us": s.wall_time / max(1, s.ticks) * 1e6, "tick_median_us": tick_med,
            "ik_iters": ik_iters, "policy_ticks": policy_ticks}


def bench_bare_physics(profile, ticks: int = 2000) -> float:
    """The same physics with nothing else: the twin reset to Grab's initial state, set-points held."""
    import mujoco

    from vias.runtime.cell import NedCell

    cell = NedCell(profile)
    cell.open(0)
    cell.reset("grab", np.random.default_rng(0))
    m, d = cell.backend.model, cell.backend.data
    n = profile.n_substeps
    t0 = time.perf_counter()
    for _ in range(ticks):
        mujoco.mj_step(m, d, n)
    return (time.perf_counter() - t0) / ticks * 1e6


def bench_physics_floor(profile, episodes: int, seed: int, variants: bool = False) -> dict:
    """What physics alone costs on the run's own states: the twin's ``write`` (the set-point ramp and
    its mj_step calls, nothing else) replayed from the full physics state recorded before every
    write of the same run, one after another with no Python loop around them. Returned per physics
    rate: the profile's sim_dt, and twice it (half the rate) from the same states, for comparison."""
    import mujoco

    from vias.runtime.backends.mujoco_twin import MujocoTwin
    from vias.runtime.loop import run

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    recorded: list[tuple[np.ndarray, object, object, float]] = []
    ncon: list[int] = []
    original = MujocoTwin._write

    def recording_write(self, t, dt, command):  # records, then writes as usual (this run is not timed)
        s = np.empty(mujoco.mj_stateSize(self.model, spec))
        mujoco.mj_getState(self.model, self.data, s, spec)
        recorded.append((s, self._last_cmd, command, dt))
        applied = original(self, t, dt, command)
        ncon.append(self.data.ncon)
        return applied

    prof = dataclasses.replace(profile, logging=dataclasses.replace(profile.logging, enabled=False))
    MujocoTwin._write = recording_write
    try:
        run(prof, seed=seed, episodes=episodes)
    finally:
        MujocoTwin._write = original
    twin = MujocoTwin(profile)
    twin.connect()
    twin.activate(0)
    out: dict = {}
    for sim_dt in (profile.rates.sim_dt, 2 * profile.rates.sim_dt):
        twin.model.opt.timestep = sim_dt
        mujoco.mj_resetData(twin.model, twin.data)  # zeroes MuJoCo's timers
        times, same = _replay(twin, recorded, original, check_next=True)
        out[sim_dt] = (median_us(times), same, len(recorded) - 1)
        if sim_dt == profile.rates.sim_dt:  # where a step's time goes, by MuJoCo's own timers
            tm = lambda k: twin.data.timer[k].duration  # noqa: E731
            T = mujoco.mjtTimer
            out["contacts"] = (float(np.median(ncon)), int(max(ncon)),
                               (tm(T.mjTIMER_POS_COLLISION) + tm(T.mjTIMER_CONSTRAINT)) / tm(T.mjTIMER_STEP))
    twin.model.opt.timestep = profile.rates.sim_dt
    if variants:
        out["variants"] = physics_variants(twin, recorded, original)
    twin.disconnect()
    return out


def _replay(twin, recorded, write, check_next: bool = False) -> tuple[np.ndarray, int]:
    """Time ``write`` from each recorded state on the twin's current model and data: [s] per tick,
    and (``check_next``) on how many ticks the result is the next recorded state, bit for bit."""
    import mujoco

    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    m, d = twin.model, twin.data
    times = np.empty(len(recorded))
    after = np.empty_like(recorded[0][0])
    same = 0
    for i, (s, last, cmd, dt) in enumerate(recorded):
        mujoco.mj_setState(m, d, s, spec)
        twin._last_cmd = last
        t0 = time.perf_counter()
        write(twin, 0.0, dt, cmd)
        times[i] = time.perf_counter() - t0
        if check_next and i + 1 < len(recorded):
            mujoco.mj_getState(m, d, after, spec)
            same += bool(np.array_equal(after, recorded[i + 1][0]))
    return times, same


def physics_variants(twin, recorded, write) -> dict[str, float]:
    """The same replay under other MuJoCo settings (each a change to a copy of the model; the states
    are the shipped model's, so this measures cost, not the behaviour a variant would have)."""
    import copy

    import mujoco

    def opt(**kw):
        def f(m):
            for k, v in kw.items():
                setattr(m.opt, k, v)
        return f

    def condim3(m):
        m.geom_condim[:] = np.minimum(m.geom_condim, 3)

    def no_contacts(m):
        m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT

    changes = {
        "as shipped (Newton, 100 iterations, pyramidal cones)": None,
        "Newton, 5 iterations / 5 line-search": opt(iterations=5, ls_iterations=5),
        "CG solver": opt(solver=mujoco.mjtSolver.mjSOL_CG),
        "PGS solver": opt(solver=mujoco.mjtSolver.mjSOL_PGS),
        "elliptic cones": opt(cone=mujoco.mjtCone.mjCONE_ELLIPTIC),
        "sparse Jacobians": opt(jacobian=mujoco.mjtJacobian.mjJAC_SPARSE),
        "Euler integrator": opt(integrator=mujoco.mjtIntegrator.mjINT_EULER),
        "condim 3 everywhere (no torsional friction)": condim3,
        "contacts off (not a twin; for scale)": no_contacts,
    }
    base_model, base_data = twin.model, twin.data
    models = {}
    for name, f in changes.items():
        m = copy.copy(base_model)
        if f:
            f(m)
        models[name] = m
    # cheaper contact geometry: the scene recompiled with primitives that make fewer contacts (the
    # same joints, so the recorded states apply; the grasp itself would behave differently)
    for name, edit in (("finger pads as capsules (r 2 mm)", _pads_as_capsules), ("table top as a plane", _table_as_plane),
                       ("both of these", lambda g: (_pads_as_capsules(g), _table_as_plane(g)))):
        spec = mujoco.MjSpec.from_file(str(twin.profile.resolve(twin.profile.robot.scene)))
        edit({g.name: g for g in spec.geoms})
        m = spec.compile()
        m.opt.timestep = base_model.opt.timestep
        assert m.nq == base_model.nq and m.nv == base_model.nv
        models[name] = m
    best = {name: np.full(len(recorded), np.inf) for name in models}
    for _ in range(3):  # interleaved rounds, per tick the fastest kept: drift hits every variant alike
        for name, m in models.items():
            twin.model, twin.data = m, mujoco.MjData(m)
            best[name] = np.minimum(best[name], _replay(twin, recorded, write)[0])
    twin.model, twin.data = base_model, base_data
    return {name: median_us(t) for name, t in best.items()}


def _pads_as_capsules(geoms) -> None:
    import mujoco

    for n in ("finger_left_pad", "finger_right_pad"):
        geoms[n].type = mujoco.mjtGeom.mjGEOM_CAPSULE
        geoms[n].size = [0.002, 0.01, 0.0]


def _table_as_plane(geoms) -> None:
    import mujoco

    t = geoms["table_top"]
    t.type = mujoco.mjtGeom.mjGEOM_PLANE
    t.size = [0.45, 0.4, 0.01]
    t.pos = [0.0, 0.0, 0.0]  # the plane is the table's top surface


def bench_env(profile, steps: int = 1500, seed: int = 0) -> float:
    """[us] per step of the Gymnasium Grab environment (the training side of the same code path:
    controller, IK, Ruckig, physics, task; no logging, no policy), seeded random actions, resets
    included."""
    from vias.runtime.tasks.env import NedSkillEnv

    env = NedSkillEnv(task="grab", profile=profile)
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1.0, 1.0, size=(steps, 4)).astype(np.float32)
    env.reset(seed=seed)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    dt = (time.perf_counter() - t0) / steps * 1e6
    env.close()
    return dt


def bench_camera(profile, frames: int = 30) -> float:
    from vias.runtime.backends import make_backend

    b = make_backend(profile)
    b.connect()
    b.activate(0)
    lg = profile.logging
    b.render("workspace_cam", lg.camera_width, lg.camera_height)
    t0 = time.perf_counter()
    for _ in range(frames):
        b.render("workspace_cam", lg.camera_width, lg.camera_height)
    dt = (time.perf_counter() - t0) / frames * 1e6
    b.disconnect()
    return dt


def bench_policy(n: int = 3000) -> tuple[float, float]:
    """ORT vs torch eager on the same exported network (an untrained PPO MLP of the shipped shape)."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from vias.runtime.policy import OnnxPolicy
    from vias.runtime.tasks import OBS_LAYOUT
    from vias.runtime.tasks.env import NedSkillEnv
    from vias.training.export import ExportablePolicy, export_ppo

    torch.set_num_threads(1)
    venv = VecNormalize(make_vec_env(NedSkillEnv, n_envs=1, seed=0, env_kwargs={"task": "grab"}))
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", policy_kwargs={"net_arch": [64, 64]})
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "p.onnx"
        meta = {"vias.task": "grab", "vias.obs_layout": [list(x) for x in OBS_LAYOUT], "vias.obs_dim": "23", "vias.action_dim": "4", "vias.action_semantics": "x"}
        export_ppo(model, venv, path, meta)
        pol = OnnxPolicy(path)
        module = ExportablePolicy(model.policy, venv.obs_rms.mean, venv.obs_rms.var, venv.clip_obs).eval()
        obs = np.random.default_rng(0).normal(size=(n, 23)).astype(np.float32)
        for o in obs[:200]:
            pol(o)
        t0 = time.perf_counter()
        for o in obs:
            pol(o)
        ort_us = (time.perf_counter() - t0) / n * 1e6
        with torch.inference_mode():
            tobs = torch.from_numpy(obs)
            for i in range(200):
                module(tobs[i : i + 1])
            t0 = time.perf_counter()
            for i in range(n):
                module(tobs[i : i + 1]).numpy()
            torch_us = (time.perf_counter() - t0) / n * 1e6
    return ort_us, torch_us


def bench_ik(profile, n: int = 2000) -> tuple[float, float, float]:
    """Warm-started IK on reachable targets: each target is the FK of a configuration one tick of
    motion away (<= 0.05 rad per joint) from the warm start, as in the control loop."""
    from vias.runtime.kinematics import ArmKinematics

    k = ArmKinematics(profile.resolve(profile.robot.kinematics), profile.robot.tcp_frame)
    ik = profile.ik
    rng = np.random.default_rng(0)
    times, ok, iters = [], 0, []
    for _ in range(n):
        q0 = rng.uniform(k.q_min * 0.8, k.q_max * 0.8)
        q1 = np.clip(q0 + rng.uniform(-0.05, 0.05, 6), k.q_min, k.q_max)
        target = k.fk(q1)
        t0 = time.perf_counter()
        r = k.solve(target, q0, max_iters=ik.max_iters, eps_pos=ik.eps_pos, eps_rot=ik.eps_rot, damping=ik.damping, step=ik.step, rot_weight=ik.rot_weight)
        times.append(time.perf_counter() - t0)
        ok += r.success
        iters.append(r.iters)
    return median_us(times), ok / n, float(np.median(iters))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--profile", default="ned_sim")
    ap.add_argument("--episodes", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--physics-variants", action="store_true", help="also replay the physics under other solver/contact settings")
    ap.add_argument("--loop-only", action="store_true",
                    help="only the control loop, the bare mj_step loop and the training env (what tools/bench_compare.py times)")
    ap.add_argument("--json", type=Path, help="also write the figures to this JSON file")
    args = ap.parse_args()
    if args.episodes < 1:
        ap.error("--episodes must be >= 1")
    figures: dict[str, float] = {}

    from vias.runtime.config import load_profile

    profile = load_profile(args.profile)
    ctrl_dt = profile.rates.ctrl_dt
    print(f"# bench_runtime: profile {profile.name}, {1 / ctrl_dt:.0f} Hz control over {1 / profile.rates.sim_dt:.0f} Hz physics")
    res = bench_loop(profile, args.episodes, args.seed)
    s = res["summary"]
    print(f"\n## control loop ({s.ticks} ticks, {res['policy_ticks']} of them policy ticks; Rerun logging on, camera off)")
    print(f"{'stage':<10} {'median/call [us]':>17} {'mean/policy tick [us]':>22}")
    total = 0.0
    for name, (med, per_tick, calls) in res["stages"].items():
        total += per_tick
        print(f"{name:<10} {med:>17.1f} {per_tick:>22.1f}")
    print(f"{'sum':<10} {'':>17} {total:>22.1f}")
    it = res["ik_iters"]
    print(f"IK in the loop: median {np.median(it):.0f} iterations, 95th percentile {np.percentile(it, 95):.0f}, {len(it)} solves")
    tick_us = res["tick_us"]
    print(f"median tick (policy tick start to start): {res['tick_median_us']:.1f} us  (target <= 400 us)")
    print(f"tick (wall time / ticks, whole loop): {tick_us:.1f} us  -> real-time factor {ctrl_dt * 1e6 / tick_us:.1f}x at {1 / ctrl_dt:.0f} Hz")
    bare = bench_bare_physics(profile)
    print(f"bare mj_step loop ({profile.n_substeps} steps/tick): {bare:.1f} us/tick -> wall time per tick / bare = {tick_us / bare:.2f}x, "
          f"median tick / bare = {res['tick_median_us'] / bare:.2f}x")
    env_us = bench_env(profile)
    print(f"training env (Gymnasium Grab, random actions, no logging): {env_us:.1f} us/step = {1e6 / env_us:.0f} steps/s; "
          f"env step / bare = {env_us / bare:.2f}x")
    per_tick = {name: v[1] for name, v in res["stages"].items()}
    # drift-robust: the control work per tick relative to the physics of the same ticks (measured
    # tick by tick side by side, so a machine that slows down slows both)
    control_over_physics = sum(v for name, v in per_tick.items() if name != "physics") / per_tick["physics"]
    print(f"non-physics stages / physics stage, per tick: {control_over_physics:.3f}")
    figures.update(tick_median_us=res["tick_median_us"], tick_wall_us=tick_us, bare_us=bare, env_step_us=env_us,
                   control_over_physics=control_over_physics, **{f"stage_{k}_us_per_tick": v for k, v in per_tick.items()})
    if args.loop_only:
        _write_json(args.json, figures)
        return
    floor = bench_physics_floor(profile, args.episodes, args.seed, variants=args.physics_variants)
    variants = floor.pop("variants", None)
    ncon_med, ncon_max, contact_share = floor.pop("contacts")
    (dt1, (f1, same, n)), (dt2, (f2, _, _)) = floor.items()
    print(f"physics alone, replayed from this run's recorded states (median per tick, no Python around it):\n"
          f"  {1 / dt1:.0f} Hz ({round(ctrl_dt / dt1)} steps/tick): {f1:.1f} us = {f1 / 400 * 100:.0f} % of the 400 us target "
          f"(the replay reproduces the run's next state bit for bit on {same}/{n} ticks; the rest follow a reset)\n"
          f"  {1 / dt2:.0f} Hz ({round(ctrl_dt / dt2)} steps/tick) from the same states: {f2:.1f} us")
    print(f"  contacts after a tick: median {ncon_med:.0f}, max {ncon_max}; collision + constraint solving "
          f"{contact_share * 100:.0f} % of mj_step time (MuJoCo's timers)")
    print(f"  everything but physics in the loop (median tick - {1 / dt1:.0f} Hz floor): {res['tick_median_us'] - f1:.1f} us")
    if variants:
        ref = next(iter(variants.values()))
        print("  the same replay under other MuJoCo settings (median per tick of the best of 3 interleaved rounds):")
        for name, us in variants.items():
            print(f"    {name:<52} {us:7.1f} us  {us / ref:5.2f}x")
    cam = bench_camera(profile)
    print(f"camera render {profile.logging.camera_width}x{profile.logging.camera_height}: {cam:.0f} us/frame (at {profile.logging.camera_hz:g} Hz: {cam * profile.logging.camera_hz * ctrl_dt:.0f} us/tick amortised)")
    ort_us, torch_us = bench_policy()
    print(f"\n## policy inference (64x64 MLP, batch 1)\nONNX Runtime {ort_us:.1f} us, torch eager {torch_us:.1f} us -> ORT / torch = {ort_us / torch_us:.2f}x")
    ik_us, ik_ok, ik_it = bench_ik(profile)
    print(f"\n## IK (warm-started, reachable targets)\nmedian {ik_us:.1f} us, median iterations {ik_it:.0f}, converged {ik_ok * 100:.2f} %")
    figures.update(physics_floor_us=f1, physics_floor_half_rate_us=f2, camera_us=cam, ort_us=ort_us, torch_us=torch_us,
                   ik_us=ik_us, ik_converged=ik_ok)
    _write_json(args.json, figures)


def _write_json(path: Path | None, figures: dict) -> None:
    if path is not None:
        import json

        path.write_text(json.dumps(figures, indent=1))


if __name__ == "__main__":
    main()
