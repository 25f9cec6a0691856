"""Hardware/sim profiles: TOML files in ``hw_profiles/`` validated into frozen dataclasses.

A profile is data. Every field is declared here with its type; an unknown, missing or mistyped
field raises :class:`ProfileError` with one line naming the file and the dotted field.

The validator is a few lines of hand-written code over ``dataclasses.fields`` rather than a
pydantic model: it keeps the typed config as plain dataclasses (cheap attribute access in the
control loop, trivially picklable) and the error format exactly one line.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
PROFILE_DIR = REPO_ROOT / "hw_profiles"
TASK_STARTS = ("reset", "home")


class ProfileError(ValueError):
    """A profile could not be loaded; the message is one line naming the file and the field."""


@dataclass(frozen=True)
class RobotConfig:
    name: str
    scene: str  # MJCF scene for the MuJoCo twin (includes the arm model)
    kinematics: str  # MJCF arm model read by Pinocchio: the same file the scene includes
    tcp_frame: str = "tcp"


@dataclass(frozen=True)
class BackendConfig:
    type: str  # registered backend name: "mujoco", "mirror_mock", ...
    realtime: bool = False  # sim only: pace the loop to wall-clock real time
    options: dict[str, Any] = field(default_factory=dict)  # backend-specific (bus channel, ports, ...)


@dataclass(frozen=True)
class RatesConfig:
    ctrl_dt: float  # control period [s]
    sim_dt: float  # physics step [s]; ctrl_dt must be an integer multiple


@dataclass(frozen=True)
class LimitsConfig:
    joint_vel_scale: float  # fraction of the published per-joint max velocity used by trajectories
    joint_acc: list[float]  # [rad/s^2] per arm joint
    joint_jerk: list[float]  # [rad/s^3] per arm joint
    workspace_min: list[float]  # tcp box, base frame [m]
    workspace_max: list[float]
    ee_step: float  # [m] tcp displacement per tick for a unit action
    gripper_speed: float = 0.1  # [m/s] finger travel rate


@dataclass(frozen=True)
class IKConfig:
    max_iters: int = 60
    eps_pos: float = 1e-4  # [m]
    eps_rot: float = 1e-3  # [rad]
    damping: float = 1e-4
    step: float = 1.0
    rot_weight: float = 0.5


@dataclass(frozen=True)
class PolicyConfig:
    grab: str
    put: str


@dataclass(frozen=True)
class TaskConfig:
    sequence: list[str]  # e.g. ["grab", "put"]
    episodes: int = 5
    max_ticks: int = 150  # per task episode
    seed: int = 0
    settle_ticks: int = 10  # between skills: hold the TCP and the gripper so the next skill starts at rest
    start: str = "reset"  # episode start: "reset" (randomized scene, sim backends) | "home" (move the arm home, objects as they are)
    home_ticks: int = 250  # "home": the most ticks homing may take before the run stops


@dataclass(frozen=True)
class LoggingConfig:
    rrd_path: str = "runs/{profile}_seed{seed}.rrd"
    enabled: bool = True
    camera_hz: float = 5.0  # camera images are rate-limited; 0 disables them
    camera_width: int = 320
    camera_height: int = 240
    flush_ticks: int = 250  # per-tick scalars are batched and sent every N ticks
    spawn_viewer: bool = False


@dataclass(frozen=True)
class Profile:
    name: str
    robot: RobotConfig
    backend: BackendConfig
    rates: RatesConfig
    limits: LimitsConfig
    policy: PolicyConfig
    task: TaskConfig
    ik: IKConfig = field(default_factory=IKConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    path: str = ""  # where it was loaded from (set by the loader, not by the file)
    # which file of an extends chain set each dotted key (set by the loader): lets the errors of
    # tables checked later, such as backend.options, name the base file that set the bad field
    origin: dict[str, str] = field(default_factory=dict, compare=False, repr=False)

    def resolve(self, rel: str) -> Path:
        """Resolve a path from the profile: absolute, else relative to the repository root."""
        p = Path(rel)
        return p if p.is_absolute() else REPO_ROOT / p

    @property
    def n_substeps(self) -> int:
        return int(round(self.rates.ctrl_dt / self.rates.sim_dt))


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _check(value: Any, tp: Any, where: str, src: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ProfileError(f"{src}: [{where}] must be a table, got {type(value).__name__}")
        return _build(tp, value, where, src)
    if origin in (list,):
        (inner,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ProfileError(f"{src}: field '{where}' must be a list of {_type_name(inner)}, got {value!r}")
        return [_check(v, inner, f"{where}[{i}]", src) for i, v in enumerate(value)]
    if origin in (dict,):
        if not isinstance(value, dict):
            raise ProfileError(f"{src}: field '{where}' must be a table, got {value!r}")
        return dict(value)
    if origin in (typing.Union, types.UnionType):
        for alt in typing.get_args(tp):
            try:
                return _check(value, alt, where, src)
            except ProfileError:
                continue
        raise ProfileError(f"{src}: field '{where}' has the wrong type: {value!r}")
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ProfileError(f"{src}: field '{where}' must be a number, got {value!r}")
        if not math.isfinite(value):  # TOML has nan and inf; no field of a profile means either
            raise ProfileError(f"{src}: field '{where}' must be a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ProfileError(f"{src}: field '{where}' must be an integer, got {value!r}")
        return value
    if tp in (str, bool):
        if not isinstance(value, tp):
            raise ProfileError(f"{src}: field '{where}' must be {tp.__name__}, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp!r}")  # programming error, not user input


def _build(cls: type, data: dict, prefix: str, src: str) -> Any:
    hints = typing.get_type_hints(cls)
    declared = {f.name: f for f in dataclasses.fields(cls) if not (cls is Profile and f.name in ("path", "origin"))}
    unknown = sorted(set(data) - set(declared))
    if unknown:
        where = f"{prefix}.{unknown[0]}" if prefix else unknown[0]
        raise ProfileError(f"{src}: unknown field '{where}' (allowed: {', '.join(declared) or 'none'})")
    kwargs = {}
    for name, f in declared.items():
        where = f"{prefix}.{name}" if prefix else name
        if name not in data:
            has_default = f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            if has_default:
                continue
            raise ProfileError(f"{src}: missing field '{where}'")
        kwargs[name] = _check(data[name], hints[name], where, src)
    return cls(**kwargs)


def parse_table(cls: type, data: dict, prefix: str, src: str) -> Any:
    """Validate ``data`` into the dataclass ``cls`` with the profile's rules and one-line errors; for
    tables a component declares itself, e.g. a backend's ``backend.options``."""
    return _build(cls, data, prefix, src)


def _semantic_checks(p: Profile, src: str) -> None:
    r = p.rates
    if r.ctrl_dt <= 0 or r.sim_dt <= 0:
        raise ProfileError(f"{src}: field 'rates.ctrl_dt'/'rates.sim_dt' must be positive")
    ratio = r.ctrl_dt / r.sim_dt
    if abs(ratio - round(ratio)) > 1e-9:
        raise ProfileError(f"{src}: field 'rates.ctrl_dt' must be an integer multiple of rates.sim_dt")
    lim = p.limits
    for name in ("joint_acc", "joint_jerk"):
        vals = getattr(lim, name)
        if len(vals) != 6 or min(vals) <= 0:
            raise ProfileError(f"{src}: field 'limits.{name}' must list 6 positive numbers")
    for name in ("workspace_min", "workspace_max"):
        if len(getattr(lim, name)) != 3:
            raise ProfileError(f"{src}: field 'limits.{name}' must list 3 numbers (x, y, z)")
    if any(a >= b for a, b in zip(lim.workspace_min, lim.workspace_max)):
        raise ProfileError(f"{src}: field 'limits.workspace_min' must be below limits.workspace_max")
    if not 0 < lim.joint_vel_scale <= 1:
        raise ProfileError(f"{src}: field 'limits.joint_vel_scale' must be in (0, 1]")
    # a negative step or speed would invert the policy's actions; zero would freeze them
    for name in ("ee_step", "gripper_speed"):
        if getattr(lim, name) <= 0:
            raise ProfileError(f"{src}: field 'limits.{name}' must be positive, got {getattr(lim, name)!r}")
    t = p.task
    for name, low in (("episodes", 1), ("max_ticks", 1), ("settle_ticks", 0)):
        if getattr(t, name) < low:
            raise ProfileError(f"{src}: field 'task.{name}' must be at least {low}, got {getattr(t, name)!r}")
    lg = p.logging
    if lg.camera_hz < 0:
        raise ProfileError(f"{src}: field 'logging.camera_hz' must be >= 0 (0 disables images), got {lg.camera_hz!r}")
    if lg.camera_hz > 0 and (lg.camera_width < 1 or lg.camera_height < 1):
        raise ProfileError(f"{src}: field 'logging.camera_width'/'camera_height' must be at least 1")
    try:
        lg.rrd_path.format(profile=p.name, seed=0)
    except (KeyError, IndexError, ValueError, AttributeError, TypeError) as e:
        raise ProfileError(f"{src}: field 'logging.rrd_path' may use only {{profile}} and {{seed}} (write {{{{ and }}}} for literal "
                           f"braces), got {lg.rrd_path!r} ({type(e).__name__}: {e})") from None
    if p.task.start not in TASK_STARTS:
        raise ProfileError(f"{src}: field 'task.start' must be one of {', '.join(TASK_STARTS)}, got {p.task.start!r}")
    if p.task.home_ticks < 1:
        raise ProfileError(f"{src}: field 'task.home_ticks' must be at least 1")
    if p.logging.flush_ticks < 1:
        raise ProfileError(f"{src}: field 'logging.flush_ticks' must be at least 1 (1 sends every tick)")
    ik = p.ik
    if ik.damping <= 0:
        # the IK's damped normal matrix J J^T + damping I is positive definite only for damping > 0
        raise ProfileError(f"{src}: field 'ik.damping' must be positive")
    if ik.max_iters < 1 or ik.eps_pos <= 0 or ik.eps_rot <= 0 or ik.step <= 0 or ik.rot_weight < 0:
        raise ProfileError(f"{src}: field 'ik' needs max_iters >= 1, positive eps_pos, eps_rot and step, and rot_weight >= 0")
    if not p.task.sequence:
        raise ProfileError(f"{src}: field 'task.sequence' is empty (list the skills to run, e.g. [\"grab\", \"put\"])")
    for t in p.task.sequence:
        if t not in ("grab", "put"):
            raise ProfileError(f"{src}: field 'task.sequence' has unknown task {t!r} (known: grab, put)")
    if p.task.seed < 0:
        raise ProfileError(f"{src}: field 'task.seed' must be >= 0, got {p.task.seed!r}")
    for name in ("scene", "kinematics"):
        f = p.resolve(getattr(p.robot, name))
        if not f.is_file():
            raise ProfileError(f"{src}: field 'robot.{name}': file not found: {f}")


def resolve_profile_path(name_or_path: str, relative_to: Path | None = None) -> Path:
    """``--profile`` takes a name from hw_profiles/ (``ned_sim``) or a path to a TOML file.

    A name is looked up in hw_profiles/ unless it looks like a path (a ``.toml`` suffix, a ``/``) or
    names a file here: a folder that happens to be called ``ned_sim`` does not hide the profile. A
    relative path is taken from ``relative_to`` when given (``extends`` in a profile: the folder of the
    file that says it, as other tools' ``extends`` do), else from the current directory."""
    p = Path(name_or_path)
    if relative_to is not None and not p.is_absolute():
        p = relative_to / p
    if p.suffix == ".toml" or p.is_file() or "/" in name_or_path:
        if p.is_dir():
            raise ProfileError(f"{p}: is a folder, not a profile file (profiles are TOML files, e.g. hw_profiles/ned_sim.toml)")
        if not p.exists():
            raise ProfileError(f"{p}: profile file not found")
        return p
    cand = PROFILE_DIR / f"{name_or_path}.toml"
    if not cand.exists():
        known = ", ".join(sorted(x.stem for x in PROFILE_DIR.glob("*.toml")))
        raise ProfileError(f"{name_or_path}: no such profile in {PROFILE_DIR} (known: {known})")
    return cand


def _merge(base: dict, child: dict) -> dict:
    """Deep merge of TOML tables: the child's values win, tables merge key by key."""
    out = dict(base)
    for k, v in child.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _keys(table: dict, prefix: str = "") -> list[str]:
    """Every dotted key of a TOML table, tables and leaves (``backend``, ``backend.options.drives``)."""
    out = []
    for k, v in table.items():
        out.append(prefix + k)
        if isinstance(v, dict):
            out += _keys(v, f"{prefix}{k}.")
    return out


def _read_toml(path: Path, chain: tuple[str, ...] = (), origin: dict[str, str] | None = None) -> dict:
    """The profile's table, with ``extends = "<profile>"`` resolved (a base profile's tables, overridden).
    ``origin`` is filled with the file each dotted key was last set in (a base's, or this one's).

    A file that sets another ``backend.type`` than its base starts that backend's ``options``
    afresh: they belong to a backend type, and TOML cannot empty a table, so the base's options
    merged in were unknown fields of the new type (a CAN profile extending a twin profile with
    ``read_delay_ticks``)."""
    src = str(path)
    origin = {} if origin is None else origin
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(f"{src}: not valid TOML: {e}") from None
    except UnicodeDecodeError as e:
        raise ProfileError(f"{src}: not a text file in UTF-8, as TOML must be ({e.reason} at byte {e.start})") from None
    except OSError as e:
        raise ProfileError(f"{src}: cannot read the profile: {e.strerror or e}") from None
    base = data.pop("extends", None)
    if base is None:
        origin.update(dict.fromkeys(_keys(data), src))
        return data
    if not isinstance(base, str):
        raise ProfileError(f"{src}: field 'extends' must be a profile name or path, got {base!r}")
    try:
        base_path = resolve_profile_path(base, relative_to=path.parent)
    except ProfileError as e:
        raise ProfileError(f"{src}: field 'extends': {e}") from None
    key = str(base_path.resolve())
    if key in chain or key == str(path.resolve()):
        raise ProfileError(f"{src}: field 'extends' makes a cycle through {base_path}")
    parent = _read_toml(base_path, (*chain, str(path.resolve())), origin)
    parent.pop("name", None)  # a derived profile is named by its own file unless it says otherwise
    mine, theirs = data.get("backend"), parent.get("backend")
    if isinstance(mine, dict) and isinstance(theirs, dict) and "type" in mine and mine["type"] != theirs.get("type"):
        parent["backend"] = {k: v for k, v in theirs.items() if k != "options"}
        for k in [k for k in origin if k.startswith("backend.options")]:
            del origin[k]
    origin.update(dict.fromkeys(_keys(data), src))
    return _merge(parent, data)


_DOTTED = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z_][A-Za-z0-9_]*)+")


def _blame(e: ProfileError, src: str, origin: dict[str, str]) -> ProfileError:
    """``e`` (about the merged profile ``src``) with the file that set its field(s) named, when that
    is a base profile: an error in a base was reported as the derived file's, which does not say it.
    Every dotted field the message names counts (``'rates.ctrl_dt' must be an integer multiple of
    rates.sim_dt`` names two, perhaps set in two files); only the text after ``src: `` is read."""
    text = str(e)
    body = text[len(src) + 2:] if text.startswith(f"{src}: ") else text
    if "missing field" in body:  # a field no file set has no file to blame
        return e
    tables = {k for k in origin if "." not in k}
    where: dict[str, str] = {}
    for field_ in dict.fromkeys(_DOTTED.findall(body)):
        if field_.split(".")[0] not in tables:
            continue  # a file name, a value: not a field
        key = field_
        while key and key not in origin:
            key = key.rpartition(".")[0]  # a list index or an unset child: the nearest table that was set
        if key:
            where[field_] = origin[key]
    if not where or set(where.values()) == {src}:
        return e
    name = Path(src).name
    if len(set(where.values())) == 1:
        return ProfileError(f"{e} (set in {next(iter(where.values()))}, which {name} extends)")
    parts = ", ".join(f"{f} in {'this file' if o == src else o}" for f, o in where.items())
    return ProfileError(f"{e} (set in: {parts}; {name} extends the others)")


@contextlib.contextmanager
def blamed(profile: Profile):
    """Checks of a profile's tables made after loading (a backend's ``backend.options``): a
    ProfileError raised inside names the base file that set the field, as the loader's own do."""
    try:
        yield
    except ProfileError as e:
        raise _blame(e, profile.path or profile.name, profile.origin) from None


def load_profile(name_or_path: str) -> Profile:
    """Load and validate a profile. ``extends = "ned_sim"`` at the top of a file takes that profile's
    tables and overrides only what the file sets (e.g. ``[policy]`` for another pair of policies)."""
    path = resolve_profile_path(name_or_path)
    src = str(path)
    origin: dict[str, str] = {}
    data = _read_toml(path, origin=origin)
    data.setdefault("name", path.stem)
    try:
        prof = _build(Profile, data, "", src)
        prof = dataclasses.replace(prof, path=src, origin=dict(origin))
        _semantic_checks(prof, src)
    except ProfileError as e:
        raise _blame(e, src, origin) from None
    return prof
