"""Configuration: one dataclass per stage under DynSlamConfig.

Defaults live here and only here. A YAML file lists overrides; ``--set a.b=v`` overrides on top.
Unknown keys are an error naming the dotted path and the closest valid key; values are type-
checked and range-checked from the field metadata (``choices``, ``min``, ``max``). The resolved
config is written into every run folder (config.yaml) and can be loaded back.
"""

from __future__ import annotations

import dataclasses
import difflib
import typing
from dataclasses import dataclass, field

from dynslam.errors import ConfigError


def _f(default, help: str, **meta):
    """A config field with its help text and checks (choices, min, max)."""
    meta["help"] = help
    if isinstance(default, list):
        return field(default_factory=lambda d=default: list(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class InputConfig:
    camera: str = _f("auto", "camera calibration: auto (camera.yaml, else from the folder name) or a preset",
                     choices=("auto", "freiburg1", "freiburg2", "freiburg3", "ros_default", "bonn"))
    depth_factor: float = _f(0.0, "stored depth units per metre; 0 = the camera's (5000 for TUM)", min=0.0)
    max_difference: float = _f(0.02, "rgb-depth association tolerance in seconds (no associations.txt)", min=0.0)
    min_depth: float = _f(0.1, "depth readings nearer than this (m) are treated as invalid", min=0.0)
    max_depth: float = _f(6.0, "depth readings further than this (m) are treated as invalid", min=0.0)
    on_bad_frame: str = _f("skip", "a frame whose files are missing or corrupt: skip it (with a warning) or stop",
                           choices=("skip", "stop"))


@dataclass
class DetectionConfig:
    model: str = _f("", "path of a YOLO ONNX model ('' = no detector; semantic masking needs one)")
    names: str = _f("", "class names file, one per line ('' = coco.names beside the model, else COCO)")
    format: str = _f("auto", "output layout of the model", choices=("auto", "fastestv2", "yolov5", "yolov8"))
    input_size: int = _f(0, "network input size in pixels (0 = from the model)", min=0)
    score_threshold: float = _f(0.25, "minimum class score of a detection", min=0.0, max=1.0)
    nms_threshold: float = _f(0.45, "IoU above which overlapping boxes of a class are suppressed", min=0.0, max=1.0)
    dynamic_classes: list = _f(["person"], "class names treated as dynamic")
    threads: int = _f(1, "onnxruntime intra-op threads", min=1)


@dataclass
class MaskingConfig:
    mode: str = _f("motion", "what marks pixels dynamic", choices=("none", "semantic", "motion", "semantic+motion"))


@dataclass
class OdometryConfig:
    method: str = _f("dvo", "frame-to-keyframe tracker",
                     choices=("dvo", "open3d-hybrid", "open3d-p2plane", "open3d-intensity", "groundtruth"))


@dataclass
class KeyframeConfig:
    max_translation: float = _f(0.10, "new keyframe when the camera moved this far (m) from the keyframe", min=0.0)
    max_rotation_deg: float = _f(8.0, "new keyframe when the camera turned this much (deg)", min=0.0)
    min_valid_fraction: float = _f(0.45, "new keyframe when fewer reference pixels than this still match",
                                   min=0.0, max=1.0)
    max_frames: int = _f(60, "new keyframe at least every this many frames", min=1)


@dataclass
class LoopConfig:
    enabled: bool = _f(True, "detect and close loops between keyframes")


@dataclass
class BackendConfig:
    robust_kernel: str = _f("cauchy", "robust kernel on loop factors", choices=("cauchy", "huber", "none"))


@dataclass
class MappingConfig:
    enabled: bool = _f(True, "fuse keyframes into a TSDF map and export mesh and points")
    voxel_size: float = _f(0.02, "TSDF voxel size (m)", min=0.001)


@dataclass
class RunConfig:
    initial_pose: str = _f("identity", "pose of the first frame", choices=("identity", "groundtruth"))
    threads: int = _f(2, "worker threads (OpenCV, OpenMP, onnxruntime share them)", min=1)
    checkpoint_every: int = _f(200, "frames between resume checkpoints", min=1)


@dataclass
class DynSlamConfig:
    input: InputConfig = field(default_factory=InputConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    masking: MaskingConfig = field(default_factory=MaskingConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    keyframes: KeyframeConfig = field(default_factory=KeyframeConfig)
    loops: LoopConfig = field(default_factory=LoopConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    run: RunConfig = field(default_factory=RunConfig)


# ---- loading, overriding, dumping ------------------------------------------------------------

def _closest(name: str, options) -> str:
    match = difflib.get_close_matches(name, list(options), n=1, cutoff=0.0)
    return f"; did you mean {match[0]!r}?" if match else ""


def _coerce(dotted: str, value, f: dataclasses.Field, type_hint):
    """Check one value against its field's type and metadata; return it converted."""
    origin = typing.get_origin(type_hint) or type_hint
    try:
        if origin is bool:
            if isinstance(value, str) and value.lower() in ("true", "false", "yes", "no", "on", "off", "1", "0"):
                value = value.lower() in ("true", "yes", "on", "1")
            if not isinstance(value, bool):
                raise TypeError
        elif origin is int:
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise TypeError
            value = int(value)
        elif origin is float:
            if isinstance(value, bool):
                raise TypeError
            value = float(value)
        elif origin is str:
            if value is None:
                value = ""
            if not isinstance(value, (str, int, float)) or isinstance(value, bool):
                raise TypeError
            value = str(value)
        elif origin is list:
            if isinstance(value, str):
                value = [v.strip() for v in value.split(",") if v.strip()]
            if not isinstance(value, (list, tuple)):
                raise TypeError
            value = [str(v) for v in value]
    except (TypeError, ValueError):
        raise ConfigError(f"config key {dotted}: expected {origin.__name__}, got {value!r}") from None
    meta = f.metadata
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"config key {dotted}: {value!r} is not one of {', '.join(map(str, meta['choices']))}"
                          f"{_closest(str(value), meta['choices'])}")
    if "min" in meta and value < meta["min"]:
        raise ConfigError(f"config key {dotted}: {value!r} is below the minimum {meta['min']}")
    if "max" in meta and value > meta["max"]:
        raise ConfigError(f"config key {dotted}: {value!r} is above the maximum {meta['max']}")
    return value


def _apply(obj, data: dict, prefix: str, source: str) -> None:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: {prefix or 'the top level'} must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(obj)}
    hints = typing.get_type_hints(type(obj))
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in fields:
            valid = [f"{prefix}{k}" for k in fields]
            raise ConfigError(f"{source}: unknown config key {dotted!r}{_closest(dotted, valid)}")
        f = fields[key]
        if dataclasses.is_dataclass(getattr(obj, key)):
            _apply(getattr(obj, key), value if value is not None else {}, dotted + ".", source)
        else:
            setattr(obj, key, _coerce(dotted, value, f, hints[key]))


def all_keys(cfg=None) -> list[str]:
    """Every dotted key of the config, in order."""
    cfg = cfg or DynSlamConfig()
    keys = []
    for f in dataclasses.fields(cfg):
        for g in dataclasses.fields(getattr(cfg, f.name)):
            keys.append(f"{f.name}.{g.name}")
    return keys


def parse_override(text: str) -> dict:
    """'a.b=v' -> {'a': {'b': v}} with v parsed as YAML (so 0.05, true, [a, b] work)."""
    import yaml

    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE, e.g. odometry.method=dvo")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    parts = key.split(".")
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--set {text!r}: expected SECTION.KEY=VALUE{_closest(key, all_keys())}")
    return {parts[0]: {parts[1]: value}}


def load_config(path: str | None = None, overrides: list[str] | None = None,
                base: DynSlamConfig | None = None) -> DynSlamConfig:
    """Defaults, then the YAML file at ``path``, then ``overrides`` ('a.b=v' strings)."""
    import yaml

    cfg = base if base is not None else DynSlamConfig()
    if path:
        try:
            with open(path, encoding="utf-8") as fh:
                data = yaml.safe_load(fh)
        except FileNotFoundError:
            raise ConfigError(f"{path}: config file not found") from None
        except OSError as exc:
            raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({str(exc).splitlines()[0]})") from None
        if data is not None:
            _apply(cfg, data, "", path)
    for text in overrides or []:
        _apply(cfg, parse_override(text), "", "--set")
    _validate(cfg)
    return cfg


def _validate(cfg: DynSlamConfig) -> None:
    """Checks that involve more than one key."""
    if cfg.input.min_depth >= cfg.input.max_depth:
        raise ConfigError(f"config keys input.min_depth ({cfg.input.min_depth}) and input.max_depth "
                          f"({cfg.input.max_depth}): min_depth must be below max_depth")


def config_to_dict(cfg: DynSlamConfig) -> dict:
    return dataclasses.asdict(cfg)


def dump_config(cfg: DynSlamConfig) -> str:
    import yaml

    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def describe_keys() -> str:
    """A listing of every key with its default and help text (for `dynslam config`)."""
    lines = []
    cfg = DynSlamConfig()
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        lines.append(f"{f.name}:")
        for g in dataclasses.fields(section):
            default = getattr(section, g.name)
            extra = f" [{'|'.join(map(str, g.metadata['choices']))}]" if "choices" in g.metadata else ""
            lines.append(f"  {g.name}: {default!r}{extra}  # {g.metadata.get('help', '')}")
    return "\n".join(lines)
