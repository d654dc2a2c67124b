"""The daemon's configuration: a YAML file (see ``examples/config.yaml``) plus command-line overrides.

Every key has a default, so the file is optional and may hold only what differs.
Relative paths in the file are relative to the file's folder; paths given on
the command line are relative to the current folder. An unknown key or a value
of the wrong type is a :class:`ConfigError`, one line naming the file and the
key (``config.yaml: outputs[1].port: must be an integer, found 'abc'``).
"""
from __future__ import annotations

import copy
import dataclasses
import inspect
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import yaml

from calibration.file import default_calibration_path
from tracker_daemon.backends.factory import BACKENDS
from tracker_daemon.engines.smoothing import DEFAULT_SMOOTHING, chain_smoothing
from tracker_daemon.files.yaml_loader import error_line, load_yaml
from tracker_daemon.outputs import DEFAULT_PORTS, OUTPUT_ALIASES, output_kinds
from tracker_daemon.outputs.osc_sender import host_name_problem
from tracker_daemon.outputs.vmc import VMCOutput
from tracker_daemon.outputs.vrchat import VRChatOutput, parse_trackers
from tracker_daemon.paths import DEFAULT_MODEL_DIR, EXAMPLES_DIR
from tracker_daemon.tracking.sensors import LossPolicy

# The bundled model: model/default/ beside the tracker_daemon package (repository or site-packages).
DEFAULT_MODEL = DEFAULT_MODEL_DIR
# Where `sparseposer-daemon calibrate` writes by default (per-user config folder).
DEFAULT_CALIBRATION = str(default_calibration_path())

ENGINES = ("onnx", "ik")
LOST_POLICIES: tuple[str, ...] = tuple(p.value for p in LossPolicy)


class ConfigError(ValueError):
    """A configuration that cannot be used; ``str`` is one line naming the file and key."""


@dataclass
class OutputConfig:
    kind: str  # vmc | vrchat (tracker_daemon.outputs.output_kinds())
    host: str = "127.0.0.1"
    port: int | None = None  # None: the kind's default (VMC 39539, VRChat 9000)
    options: dict[str, Any] = field(default_factory=dict)  # kind-specific (trackers, send_head, root, ...)

    @property
    def port_or_default(self) -> int | None:
        """The port it sends to: its own, or its kind's default (None: a kind without one)."""
        return self.port if self.port is not None else DEFAULT_PORTS.get(self.kind)

    def describe(self) -> str:
        port = self.port_or_default
        return f"{self.kind} -> {self.host}:{port if port is not None else '?'}"


def default_outputs() -> list[OutputConfig]:
    return [OutputConfig("vmc"), OutputConfig("vrchat")]


@dataclass
class DaemonConfig:
    backend: str = "openvr"  # openvr (live SteamVR) | replay (a pose log)
    log: str | None = None  # pose log for the replay backend
    realtime: bool = True  # replay at the log's own clock; False: as fast as possible
    loop: bool = False  # replay: start over at the end
    calibration: str = DEFAULT_CALIBRATION  # from `sparseposer-daemon calibrate`
    engine: str = "onnx"  # onnx (SparsePoser, the product) | ik (analytic IK baseline)
    model: str = str(DEFAULT_MODEL)  # folder (or .onnx file) of the ONNX model
    threads: int = 1  # inference threads
    rate_hz: float = 60.0
    hold_s: float = 0.5  # a lost device holds its last pose this long (as the model was trained)
    resume_blend_frames: int = 10  # a device that comes back is blended in over this many frames
    lost_policy: str = "follow"  # after hold_s: follow (ride with the body) | hold | freeze (whole avatar)
    reach: bool = True  # the reach step: hands, feet and head exactly on their devices (engines/reach.py)
    smoothing: float = DEFAULT_SMOOTHING  # the network's pose low-passed before the reach, 0 (off) to <1 (engines/smoothing.py)
    calibration_hold: bool = True  # the calibration T-pose while the user still stands in it (tracking/calibration_hold.py)
    # The plausibility gate (tracker_daemon/tracking/gate.py): a device pose outside these is lost tracking.
    room_m: float = 30.0  # farther from the tracking-space origin
    max_device_speed_m_s: float = 20.0  # faster than this from its last believed pose
    body_reach_m: float = 2.5  # a body device farther than this from the headset
    outputs: list[OutputConfig] = field(default_factory=default_outputs)
    quiet: bool = False
    stats_json: str | None = None
    bvh_out: str | None = None
    duration_s: float | None = None  # stop after this long (None: until Ctrl+C or the log ends)
    avatar: str | None = None  # a VRM model: the VMC outputs speak to its bones (docs/outputs.md)
    view: bool = False  # serve the live 3D view on 127.0.0.1:view_port (docs/view.md)
    view_port: int = 8080
    source: str = ""  # the file this came from ("" = defaults only)

    @property
    def engine_smoothing(self) -> float:
        """The pose smoothing the engine runs with: none with ``reach: false`` (the paper's chain)."""
        return chain_smoothing(self.reach, self.smoothing)

    def validate(self, where: str = "") -> "DaemonConfig":
        w = f"{where}: " if where else ""
        if self.backend not in BACKENDS:
            raise ConfigError(f"{w}backend: must be one of {', '.join(BACKENDS)}, found {self.backend!r}")
        if self.engine not in ENGINES:
            raise ConfigError(f"{w}engine: must be one of {', '.join(ENGINES)}, found {self.engine!r}")
        if self.lost_policy not in LOST_POLICIES:
            raise ConfigError(f"{w}lost_policy: must be one of {', '.join(LOST_POLICIES)}, found {self.lost_policy!r}")
        if not (1.0 <= self.rate_hz <= 1000.0):
            raise ConfigError(f"{w}rate_hz: must be between 1 and 1000, found {self.rate_hz!r}")
        if self.threads < 1:
            raise ConfigError(f"{w}threads: must be at least 1, found {self.threads!r}")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ConfigError(f"{w}hold_s: must be a number >= 0, found {self.hold_s!r}")
        for key in ("room_m", "max_device_speed_m_s", "body_reach_m"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{w}{key}: must be a positive number, found {v!r}")
        if not (isinstance(self.smoothing, (int, float)) and 0.0 <= self.smoothing < 1.0):
            raise ConfigError(f"{w}smoothing: must be a number from 0 (off) to below 1, found {self.smoothing!r}")
        if self.resume_blend_frames < 0:
            raise ConfigError(f"{w}resume_blend_frames: must be >= 0, found {self.resume_blend_frames!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ConfigError(f"{w}duration_s: must be a positive number of seconds, found {self.duration_s!r}")
        if not (0 < int(self.view_port) < 65536):
            raise ConfigError(f"{w}view_port: must be 1..65535, found {self.view_port!r}")
        if self.backend == "replay" and not self.log:
            raise ConfigError(f"{w}log: the replay backend needs a pose log (log: FILE or --log FILE)")
        sent_to: dict[tuple[str, int], int] = {}
        for i, o in enumerate(self.outputs):
            _check_output(o, f"{w}outputs[{i}]")
            # two streams into one port reach the receiver interleaved: a body that jumps between them
            to = (str(o.host or "").strip().lower(), o.port_or_default)
            if to[1] is not None and to in sent_to:
                raise ConfigError(f"{w}outputs[{i}]: sends to {to[0]}:{to[1]}, as outputs[{sent_to[to]}] does "
                                  "(one stream a port: give one of them another port)")
            sent_to[to] = i
        return self


# --------------------------------------------------------------------------- schema

# key -> (python types accepted, may be null, is a path)
_SCALARS: dict[str, tuple[tuple[type, ...], bool, bool]] = {
    "backend": ((str,), False, False),
    "log": ((str,), True, True),
    "realtime": ((bool,), False, False),
    "loop": ((bool,), False, False),
    "calibration": ((str,), False, True),
    "engine": ((str,), False, False),
    "model": ((str,), False, True),
    "threads": ((int,), False, False),
    "rate_hz": ((int, float), False, False),
    "hold_s": ((int, float), False, False),
    "resume_blend_frames": ((int,), False, False),
    "lost_policy": ((str,), False, False),
    "reach": ((bool,), False, False),
    "smoothing": ((int, float), False, False),
    "calibration_hold": ((bool,), False, False),
    "room_m": ((int, float), False, False),
    "max_device_speed_m_s": ((int, float), False, False),
    "body_reach_m": ((int, float), False, False),
    "quiet": ((bool,), False, False),
    "stats_json": ((str,), True, True),
    "bvh_out": ((str,), True, True),
    "duration_s": ((int, float), True, False),
    "avatar": ((str,), True, True),
    "view": ((bool,), False, False),
    "view_port": ((int,), False, False),
}
_KNOWN = tuple(_SCALARS) + ("outputs",)
_TYPE_WORD = {str: "a string", int: "an integer", float: "a number", bool: "true or false"}


def _type_ok(v: Any, types: tuple[type, ...]) -> bool:
    if isinstance(v, bool):
        return bool in types
    if isinstance(v, int) and float in types:
        return True
    return isinstance(v, types)


def _expect(types: tuple[type, ...]) -> str:
    return _TYPE_WORD[float] if float in types else _TYPE_WORD[types[0]]


# The output kinds whose constructor options a config file may set (and are checked).
_OUTPUT_CLASSES: dict[str, type] = {"vmc": VMCOutput, "vrchat": VRChatOutput}


def output_option_names(kind: str) -> tuple[str, ...] | None:
    """Keyword options the output kind's constructor takes (None: unknown, not checked)."""
    cls = _OUTPUT_CLASSES.get(kind)
    if cls is None:
        return None
    params = inspect.signature(cls.__init__).parameters
    return tuple(n for n, p in params.items() if n not in ("self", "host", "port")
                 and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))


def _check_output(o: OutputConfig, where: str) -> None:
    kinds = output_kinds()
    if o.kind not in kinds:
        raise ConfigError(f"{where}.kind: unknown output {o.kind!r} (known: {', '.join(kinds)})")
    if o.port is not None and not (0 < int(o.port) < 65536):
        raise ConfigError(f"{where}.port: must be 1..65535, found {o.port!r}")
    if o.host is not None:
        if not str(o.host).strip() or host_name_problem(o.host):
            raise ConfigError(f"{where}.host: {o.host!r} is not a valid host name")
    known = output_option_names(o.kind)
    if known is not None:
        for k in o.options:
            if k not in known:
                raise ConfigError(f"{where}.{k}: unknown option for a {o.kind} output (known: "
                                  f"kind, host, port, {', '.join(known)})")
    if o.kind == "vrchat" and "trackers" in o.options:
        try:
            parse_trackers(o.options["trackers"])
        except ValueError as e:
            raise ConfigError(f"{where}.trackers: {e}") from None


def _normalise_kind(kind: str) -> str:
    k = str(kind).strip().lower().replace("-", "_")
    return OUTPUT_ALIASES.get(k, k)


def _parse_output(d: Any, where: str) -> OutputConfig:
    if isinstance(d, str):
        return parse_output_spec(d, where)
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: must be a mapping (kind, host, port, ...) or 'kind[:host[:port]]', "
                          f"found {type(d).__name__}")
    if "kind" not in d:
        raise ConfigError(f"{where}.kind: missing (vmc or vrchat)")
    kind = d["kind"]
    if not isinstance(kind, str):
        raise ConfigError(f"{where}.kind: must be a string, found {kind!r}")
    host = d.get("host", "127.0.0.1")
    if not isinstance(host, str) or not host:
        raise ConfigError(f"{where}.host: must be a host name or address, found {host!r}")
    port = d.get("port")
    if port is not None and (isinstance(port, bool) or not isinstance(port, int)):
        raise ConfigError(f"{where}.port: must be an integer, found {port!r}")
    opts = {k: v for k, v in d.items() if k not in ("kind", "host", "port")}
    if "trackers" in opts and not isinstance(opts["trackers"], (str, list)):
        raise ConfigError(f"{where}.trackers: must be a list of tracker names, found {opts['trackers']!r}")
    if opts.get("avatar") is not None and not isinstance(opts["avatar"], str):
        raise ConfigError(f"{where}.avatar: must be the path of a .vrm file, found {opts['avatar']!r}")
    return OutputConfig(kind=_normalise_kind(kind), host=host, port=port, options=opts)


def parse_output_spec(spec: str, where: str = "--output") -> OutputConfig:
    """``vmc``, ``vrchat:192.168.1.20``, ``vmc:127.0.0.1:39540``, ``vmc:[::1]:39540`` -> OutputConfig."""
    text = str(spec).strip()
    kind, _, rest = text.partition(":")
    if rest.startswith("["):  # an IPv6 address, bracketed as in URLs: [::1] or [::1]:PORT
        addr, close, tail = rest[1:].partition("]")
        if not close or (tail and not tail.startswith(":")):
            raise ConfigError(f"{where}: expected KIND:[IPv6]:PORT, found {spec!r}")
        parts = [kind, addr] + ([tail[1:]] if tail else [])
    else:
        parts = text.split(":")
    if not parts[0]:
        raise ConfigError(f"{where}: empty output (expected KIND[:HOST[:PORT]], e.g. vrchat:127.0.0.1:9000)")
    host = parts[1] if len(parts) > 1 and parts[1] else "127.0.0.1"
    port = None
    if len(parts) > 2:
        try:
            port = int(parts[2])
        except ValueError:
            raise ConfigError(f"{where}: port must be an integer in {spec!r}") from None
    if len(parts) > 3:
        raise ConfigError(f"{where}: expected KIND[:HOST[:PORT]], found {spec!r}")
    return OutputConfig(kind=_normalise_kind(parts[0]), host=host, port=port)


def config_from_dict(doc: Any, source: str = "<config>", base: Path | None = None) -> DaemonConfig:
    if doc is None:
        doc = {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{source}: must be a mapping of keys to values, found {type(doc).__name__}")
    cfg = DaemonConfig(source=source)
    for key, v in doc.items():
        if key not in _KNOWN:
            raise ConfigError(f"{source}: {key}: unknown key (known keys: {', '.join(_KNOWN)})")
        if key == "outputs":
            if v is None:
                cfg.outputs = []
                continue
            if not isinstance(v, list):
                raise ConfigError(f"{source}: outputs: must be a list of outputs, found {type(v).__name__}")
            cfg.outputs = [_parse_output(o, f"{source}: outputs[{i}]") for i, o in enumerate(v)]
            for o in cfg.outputs:  # an output's avatar file is relative to this file, like the other paths
                a = o.options.get("avatar")
                if isinstance(a, str) and base is not None and not Path(a).is_absolute():
                    o.options["avatar"] = str(base / a)
            continue
        types, nullable, is_path = _SCALARS[key]
        if v is None:
            if not nullable:
                raise ConfigError(f"{source}: {key}: must be {_expect(types)}, found null")
        elif not _type_ok(v, types):
            hint = ""
            if isinstance(v, str) and float in types:
                try:
                    number = float(v)
                except ValueError:
                    number = math.nan
                if math.isfinite(number):
                    hint = f" (YAML reads it as text: write {number!r})"
            raise ConfigError(f"{source}: {key}: must be {_expect(types)}, found {v!r}{hint}")
        if v is not None and float in types:
            try:
                v = float(v)
            except OverflowError:  # an integer beyond any float
                raise ConfigError(f"{source}: {key}: {str(v)[:12]}... ({len(str(v))} digits) is out of range") from None
        if is_path and v is not None and base is not None and not Path(v).is_absolute():
            v = str(base / v)
        setattr(cfg, key, v)
    return cfg.validate(source)


def load_config(path: str | Path | None) -> DaemonConfig:
    """The defaults, overridden by the YAML file at ``path`` (if given)."""
    if path is None:
        return DaemonConfig().validate()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such configuration file (see examples/config.yaml)") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError as e:  # PowerShell 5's `>` writes UTF-16
        raise ConfigError(f"{path}: not UTF-8 text (byte {e.start}): save it as UTF-8") from None
    try:
        doc = load_yaml(text)
    except yaml.YAMLError as e:
        where = f" {error_line(e)}:" if error_line(e) else ""
        problem = getattr(e, "problem", None) or "not valid YAML"
        raise ConfigError(f"{path}:{where} {problem}") from None
    return config_from_dict(doc, str(path), base=path.resolve().parent)


def apply_overrides(cfg: DaemonConfig, **overrides: Any) -> DaemonConfig:
    """Command-line values (None = not given) over the file's, validated again: a new config
    (``cfg`` itself is left as it was, also when the result is refused)."""
    names = {f.name for f in fields(DaemonConfig)}
    for k in overrides:
        if k not in names:
            raise ConfigError(f"command line: {k}: unknown setting")
    given = {k: v for k, v in overrides.items() if v is not None}
    given.setdefault("outputs", copy.deepcopy(cfg.outputs))  # callers edit the outputs in place
    out = dataclasses.replace(cfg, **given)
    return out.validate("command line" if not cfg.source else f"{cfg.source} + command line")


def example_config_text() -> str:
    return (EXAMPLES_DIR / "config.yaml").read_text(encoding="utf-8")
