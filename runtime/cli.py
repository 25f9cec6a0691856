"""``vias-runtime``: run a profile's policies on its backend and write a Rerun log.

    vias-runtime --profile ned_sim                 # Ned twin: Grab then Put, as fast as possible
    vias-runtime --profile ned_sim --realtime      # paced to wall-clock time
    vias-runtime --profile hw_profiles/my.toml     # a profile given by path

Bad input (profile, policy file, backend) ends with one line on stderr and exit status 2. Ctrl-C
(exit 130) and SIGTERM (exit 143) stop the run with the drives taken down and the log closed.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from dataclasses import dataclass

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
    """pace a simulated backend to wall-clock time"""
    rrd: str | None = None
    """where to write the Rerun recording (default: the profile's logging.rrd_path)"""
    spawn_viewer: bool = False
    """also stream live to a spawned Rerun viewer"""
    no_log: bool = False
    """disable Rerun logging"""
    quiet: bool = False
    """no progress lines on stderr (the summary still goes to stdout)"""


def main(argv: list[str] | None = None) -> int:
    args = tyro.cli(Args, args=argv)
    from .backends import BackendError
    from .config import REPO_ROOT, ProfileError, load_profile
    from .loop import run
    from .policy import PolicyError

    try:
        if args.seed is not None and args.seed < 0:
            raise ProfileError(f"--seed must be >= 0, got {args.seed}")
        if args.episodes is not None and args.episodes < 1:
            raise ProfileError(f"--episodes must be at least 1, got {args.episodes}")
        profile = load_profile(args.profile)
        seed = profile.task.seed if args.seed is None else args.seed
        rrd = None
        if not args.no_log and profile.logging.enabled:
            rrd = args.rrd or str(REPO_ROOT / profile.logging.rrd_path.format(profile=profile.name, seed=seed))
        if args.no_log:
            import dataclasses

            profile = dataclasses.replace(profile, logging=dataclasses.replace(profile.logging, enabled=False))
        with _sigterm_stops_the_run():
            summary = run(
                profile,
                seed=seed,
                episodes=args.episodes,
                realtime=args.realtime or None,
                rrd_path=rrd,
                spawn=args.spawn_viewer or profile.logging.spawn_viewer,
                progress=None if args.quiet else lambda line: print(f"[vias-runtime] {line}", file=sys.stderr, flush=True),
            )
    except (ProfileError, PolicyError, BackendError, FileNotFoundError) as e:
        print(f"vias-runtime: error: {e}", file=sys.stderr)
        return 2
    print(summary.format())
    return {None: 0, "Ctrl-C": 130, "SIGTERM": 143}[summary.interrupted]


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
