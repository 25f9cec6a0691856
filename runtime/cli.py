"""``vias-runtime``: run a profile's policies on its backend and write a Rerun log.

    vias-runtime --profile ned_sim                 # Ned twin: Grab then Put, as fast as possible
    vias-runtime --profile ned_sim --realtime      # paced to wall-clock time
    vias-runtime --profile hw_profiles/my.toml     # a profile given by path

Bad input (profile, policy file, backend) ends with one line on stderr and exit status 2; a run an
error stops mid-way prints its summary first. Ctrl-C (exit 130) and SIGTERM (exit 143) stop the run
with the drives taken down and the log closed. A recording already at the log's path is kept,
renamed with its time.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import tyro


@dataclass
class Args:
    profile: str = "ned_sim"
    """profile name in hw_profiles/ or a path to a TOML file"""
    seed: int | None = None
    """overrides the profile's task.seed (episode randomization)"""
    episodes: int | None = None
    """overrides the profile's task.episodes"""
    realtime: bool = False
    """pace a simulated backend to wall-clock time (overrides backend.realtime = false)"""
    no_realtime: bool = False
    """run a simulated backend as fast as it goes (overrides backend.realtime = true)"""
    rrd: str | None = None
    """where to write the Rerun recording (default: the profile's logging.rrd_path); a recording
    already there is kept, renamed with its time; missing folders on the path are made"""
    spawn_viewer: bool = False
    """also stream live to a spawned Rerun viewer (overrides logging.spawn_viewer = false)"""
    no_spawn_viewer: bool = False
    """no live viewer (overrides logging.spawn_viewer = true)"""
    no_log: bool = False
    """disable Rerun logging"""
    quiet: bool = False
    """no progress lines on stderr (the summary, warnings included, still goes to stdout)"""


def _either(on: bool, off: bool, flag: str) -> bool | None:
    """A profile setting's command-line override: True, False, or None (the profile decides)."""
    if on and off:
        from .config import ProfileError

        raise ProfileError(f"--{flag} and --no-{flag} contradict each other; give one")
    return True if on else False if off else None


def main(argv: list[str] | None = None) -> int:
    # flags come one way only (--realtime, --no-realtime; no --no-quiet or --no-no-log)
    args = tyro.cli(Args, args=argv, config=(tyro.conf.FlagCreatePairsOff,))
    from .backends import BackendError
    from .config import REPO_ROOT, ProfileError, load_profile
    from .loop import run
    from .policy import PolicyError

    progress = None if args.quiet else lambda line: print(f"[vias-runtime] {line}", file=sys.stderr, flush=True)
    try:
        if args.seed is not None and args.seed < 0:
            raise ProfileError(f"--seed must be >= 0, got {args.seed}")
        if args.episodes is not None and args.episodes < 1:
            raise ProfileError(f"--episodes must be at least 1, got {args.episodes}")
        realtime = _either(args.realtime, args.no_realtime, "realtime")
        spawn = _either(args.spawn_viewer, args.no_spawn_viewer, "spawn-viewer")
        profile = load_profile(args.profile)
        seed = profile.task.seed if args.seed is None else args.seed
        logging_on = not args.no_log and profile.logging.enabled
        if args.rrd and not logging_on:
            why = "--no-log" if args.no_log else f"{profile.path}: logging.enabled = false"
            raise ProfileError(f"--rrd {args.rrd} asks for a recording, but logging is off ({why})")
        rrd = None
        if logging_on:
            # absolute either way (a symlink kept as one), so the summary says where the log went
            rrd = str(Path(args.rrd).absolute()) if args.rrd else str(REPO_ROOT / profile.logging.rrd_path.format(profile=profile.name, seed=seed))
            if Path(rrd).is_dir():
                raise ProfileError(f"--rrd {rrd}: is a folder; give the recording's file name, e.g. {Path(rrd) / 'run.rrd'}")
            if blocker := next((p for p in Path(rrd).parents if p.exists() and not p.is_dir()), None):
                raise ProfileError(f"--rrd {rrd}: {blocker} is a file, so the recording's folder cannot be made")
        if args.no_log:
            import dataclasses

            profile = dataclasses.replace(profile, logging=dataclasses.replace(profile.logging, enabled=False))
        with _sigterm_stops_the_run():
            summary = run(
                profile,
                seed=seed,
                episodes=args.episodes,
                realtime=realtime,
                rrd_path=rrd,
                spawn=profile.logging.spawn_viewer if spawn is None else spawn,
                progress=progress,
                keep_previous_rrd=True,
            )
    except KeyboardInterrupt as e:  # before the loop took over (loading policies, opening the cell): nothing was sent
        return _stopped_while_starting(e)
    except (ProfileError, PolicyError, BackendError, FileNotFoundError) as e:
        _partial_summary(e)
        print(f"vias-runtime: error: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # a defect: its traceback, but the run's figures and log path first
        _partial_summary(e)
        raise
    print(summary.format())
    return {None: 0, "Ctrl-C": 130, "SIGTERM": 143}[summary.interrupted]


def _stopped_while_starting(e: BaseException) -> int:
    from .loop import Terminated

    sig = "SIGTERM" if isinstance(e, Terminated) else "Ctrl-C"
    print(f"vias-runtime: stopped by {sig} while starting, before the run began (nothing was sent to the robot)",
          file=sys.stderr)
    return 143 if sig == "SIGTERM" else 130


def _partial_summary(e: BaseException) -> None:
    """A run stopped by an error (a bus timeout, an EMCY, a failed homing) still prints what it did:
    the episodes and successes so far, faults, link figures and where its log is."""
    summary = getattr(e, "run_summary", None)
    if summary is not None:
        print(summary.format(), flush=True)


@contextlib.contextmanager
def _sigterm_stops_the_run():
    """SIGTERM raises :class:`~vias.runtime.loop.Terminated` in the loop, so a ``kill`` stops the run as
    Ctrl-C does (without it Python exits at once, the drives are left as they were and the log
    unflushed). Only in the main thread, where Python delivers signals."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    from .loop import Terminated

    def stop(signum, frame):
        raise Terminated()

    before = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


if __name__ == "__main__":
    sys.exit(main())
