"""Property-based tests: any input to the parsers either parses or raises DynSlamError.

Inputs are drawn both as arbitrary text/bytes and as near-valid files built from the tokens the
formats use (numbers in every spelling Python and YAML accept, file names, separators,
comments, stray NULs and carriage returns), which reach much deeper into the parsers. When an
input parses, the result must satisfy the format's invariants.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from dynslam.config import DynSlamConfig, all_keys, config_from_yaml, dump_config, load_config
from dynslam.errors import DynSlamError
from dynslam.io.tum import (
    TumSequence,
    read_associations,
    read_camera_yaml,
    read_depth,
    read_file_list,
    read_rgb,
    read_trajectory,
)

FUZZ = settings(max_examples=200, deadline=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**30, 10**30).map(str),
    st.sampled_from(["nan", "-inf", "inf", "1e400", "-0", "0x10", "1_000.5", "1.", ".5", "+3", "1e-320",
                     "1305031229.528748", "٣", "NaN", "", "--1", "1e", "0.0.0"]),
)
NAMES = st.sampled_from(["rgb/1.png", "depth/1.png", "a b", "ü.png", "#x", "../../x.png", "/abs.png", "x,y"])
SEPARATORS = st.sampled_from([" ", "  ", "\t", ",", ", ", " \t "])
JUNK_LINES = st.sampled_from(["", "#", "# timestamp tx ty tz qx qy qz qw", "   ", "\x00", "\r", "\ufeff", "\x0c"])


def line_of(tokens):
    return st.tuples(st.lists(tokens, min_size=0, max_size=10), SEPARATORS).map(lambda p: p[1].join(p[0]))


def text_file(tokens, max_lines=12):
    lines = st.lists(st.one_of(line_of(tokens), JUNK_LINES), max_size=max_lines)
    newline = st.sampled_from(["\n", "\r\n", "\r"])
    return st.tuples(lines, newline).map(lambda p: p[1].join(p[0]))


@st.composite
def mutated_rows(draw, row_tokens, max_rows=12):
    """A valid file (rows of tokens, increasing timestamps), then 0-2 random mutations: a token
    replaced by any number spelling or name, a row dropped or duplicated, a junk line."""
    n = draw(st.integers(1, max_rows))
    times = sorted(draw(st.lists(st.floats(0, 1e4), min_size=n, max_size=n, unique=True)))
    rows = [[repr(t), *draw(row_tokens)] for t in times]
    for _ in range(draw(st.integers(0, 2))):
        k = draw(st.integers(0, len(rows) - 1))
        action = draw(st.sampled_from(["token", "drop", "duplicate", "junk", "swap"]))
        if action == "token" and rows[k]:
            rows[k][draw(st.integers(0, len(rows[k]) - 1))] = draw(st.one_of(NUMBERS, NAMES))
        elif action == "drop":
            rows[k] = rows[k][:-1]
        elif action == "duplicate":
            rows.insert(k, list(rows[k]))
        elif action == "junk":
            rows.insert(k, [draw(JUNK_LINES)])
        elif action == "swap" and len(rows) > 1:
            rows[0], rows[-1] = rows[-1], rows[0]
    sep = draw(SEPARATORS)
    return "\n".join(sep.join(r) for r in rows) + "\n"


POSE_TOKENS = st.lists(st.floats(-1e3, 1e3).map(repr), min_size=7, max_size=7)
NAME_TOKENS = st.lists(NAMES, min_size=1, max_size=1)
ASSOC_TOKENS = st.tuples(NAMES, st.floats(0, 1e4).map(repr), NAMES).map(list)


@pytest.fixture(scope="module")
def fuzz_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def write(folder, name, content) -> str:
    path = folder / name
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_bytes(content.encode("utf-8", errors="surrogatepass"))
    return str(path)


ANY_TEXT = st.one_of(st.text(max_size=300), st.binary(max_size=300))


# ---- trajectory files -------------------------------------------------------------------------

@FUZZ
@given(content=st.one_of(ANY_TEXT, text_file(st.one_of(NUMBERS, NAMES)), mutated_rows(POSE_TOKENS)))
def test_trajectory_parser_parses_or_raises_dynslam_error(fuzz_dir, content):
    path = write(fuzz_dir, "traj.txt", content)
    try:
        traj = read_trajectory(path)
    except DynSlamError as exc:
        event("rejected")
        assert "\n" not in str(exc) and path in str(exc)
        return
    event("parsed")
    assert len(traj) >= 1
    assert np.all(np.diff(traj.timestamps) >= 0)
    assert np.isfinite(traj.poses).all()
    R = traj.poses[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)


# ---- list files ---------------------------------------------------------------------------------

@FUZZ
@given(content=st.one_of(ANY_TEXT, text_file(st.one_of(NUMBERS, NAMES)), mutated_rows(NAME_TOKENS)))
def test_file_list_parser_parses_or_raises_dynslam_error(fuzz_dir, content):
    path = write(fuzz_dir, "rgb.txt", content)
    try:
        entries = read_file_list(path)
    except DynSlamError as exc:
        event("rejected")
        assert "\n" not in str(exc) and path in str(exc)
        return
    event("parsed")
    times = [t for t, _ in entries]
    assert entries and all(math.isfinite(t) for t in times)
    assert all(b > a for a, b in zip(times, times[1:]))
    assert all(isinstance(name, str) and name for _, name in entries)


@FUZZ
@given(content=st.one_of(ANY_TEXT, text_file(st.one_of(NUMBERS, NAMES)), mutated_rows(ASSOC_TOKENS)))
def test_associations_parser_parses_or_raises_dynslam_error(fuzz_dir, content):
    path = write(fuzz_dir, "associations.txt", content)
    try:
        rows = read_associations(path)
    except DynSlamError as exc:
        event("rejected")
        assert "\n" not in str(exc) and path in str(exc)
        return
    event("parsed")
    assert rows and all(len(r) == 4 and math.isfinite(r[0]) and math.isfinite(r[2]) for r in rows)


@FUZZ
@given(rgb=st.one_of(text_file(st.one_of(NUMBERS, NAMES), 8), mutated_rows(NAME_TOKENS, 8)),
       depth=st.one_of(text_file(st.one_of(NUMBERS, NAMES), 8), mutated_rows(NAME_TOKENS, 8)),
       max_difference=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.just(1e5)))
def test_opening_a_sequence_parses_or_raises_dynslam_error(tmp_path_factory, rgb, depth, max_difference):
    folder = tmp_path_factory.mktemp("seq")
    write(folder, "rgb.txt", rgb)
    write(folder, "depth.txt", depth)
    try:
        seq = TumSequence(str(folder), max_difference=max_difference)
    except DynSlamError as exc:
        event("rejected")
        assert "\n" not in str(exc)
        return
    event("parsed")
    assert len(seq) >= 1
    with pytest.raises(DynSlamError):
        seq.frame(0)  # no image files exist


def mutated_camera(key, value, delete):
    cam = {"fx": 517.3, "fy": 516.5, "cx": 318.6, "cy": 255.3, "width": 640, "height": 480, "depth_factor": 5000.0}
    if delete:
        cam.pop(key, None)
    else:
        cam[key] = value
    return cam


@FUZZ
@given(content=st.one_of(
    ANY_TEXT,
    text_file(st.sampled_from(["fx:", "fy:", "cx:", "cy:", "width:", "height:", "depth_factor:", "[", "{", "- ",
                               "!!binary"]) | NUMBERS),
    st.tuples(st.sampled_from(["fx", "fy", "cx", "cy", "width", "height", "depth_factor", "fz", "1"]),
              st.one_of(st.floats(0.5, 1e3), st.integers(-2, 2000), st.floats(), st.text(max_size=4), st.none(),
                        st.booleans()),
              st.booleans()).map(lambda p: yaml_for(mutated_camera(*p))),
))
def test_camera_yaml_parses_or_raises_dynslam_error(fuzz_dir, content):
    path = write(fuzz_dir, "camera.yaml", content)
    try:
        cam = read_camera_yaml(path)
    except DynSlamError as exc:
        event("rejected")
        assert "\n" not in str(exc)
        return
    event("parsed")
    assert cam.fx > 0 and cam.fy > 0 and cam.width > 0 and cam.height > 0 and cam.depth_factor > 0


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.binary(max_size=400), keep=st.integers(0, 400))
def test_image_readers_decode_or_raise_dynslam_error(fuzz_dir, data, keep):
    import cv2

    # Arbitrary bytes, and real PNGs cut or damaged at a random place.
    ok, png = cv2.imencode(".png", np.arange(64, dtype=np.uint16).reshape(8, 8) * 1000)
    for content in (data, png.tobytes()[:keep], png.tobytes()[:keep] + data):
        path = write(fuzz_dir, "img.png", content)
        for reader in (lambda p: read_rgb(p), lambda p: read_depth(p, 5000.0)):
            try:
                img = reader(path)
            except DynSlamError as exc:
                event("rejected")
                assert "\n" not in str(exc) and path in str(exc)
                continue
            event("parsed")
            assert img.ndim in (2, 3)


DAMAGES = ("ok", "missing_rgb", "truncated_depth", "depth_8bit", "zero_depth", "saturated_depth", "colour_16bit")


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(damages=st.lists(st.sampled_from(DAMAGES), min_size=1, max_size=14))
def test_validating_damaged_frames_reports_them_or_rejects_a_sequence_without_a_usable_frame(tmp_path_factory,
                                                                                             damages):
    """Any mix of damaged frames: validation lists only damaged frames as bad, and raises (one
    line, not a per-frame error) exactly when no frame it checks can be used."""
    import cv2

    from dynslam.errors import BadFrameError, InputError
    from dynslam.io.tum import validate_sequence, write_camera_yaml, write_file_list
    from dynslam.types import CameraIntrinsics

    folder = tmp_path_factory.mktemp("damaged")
    (folder / "rgb").mkdir()
    (folder / "depth").mkdir()
    h, w = 6, 8
    texture = (np.arange(h * w * 3) * 37 % 256).astype(np.uint8).reshape(h, w, 3)  # uniform colour is unusable
    rgb, depth = [], []
    for i, damage in enumerate(damages):
        t = 100.0 + i / 30
        rgb.append((t, f"rgb/{i}.png"))
        depth.append((t, f"depth/{i}.png"))
        colour = np.full((h, w, 3), 1000, np.uint16) if damage == "colour_16bit" else texture
        if damage != "missing_rgb":
            cv2.imwrite(str(folder / rgb[-1][1]), colour)
        values = {"zero_depth": 0, "saturated_depth": 65535}.get(damage, 5000)
        image = np.full((h, w), 50, np.uint8) if damage == "depth_8bit" else np.full((h, w), values, np.uint16)
        cv2.imwrite(str(folder / depth[-1][1]), image)
        if damage == "truncated_depth":
            data = (folder / depth[-1][1]).read_bytes()
            (folder / depth[-1][1]).write_bytes(data[: len(data) // 2])
    write_file_list(str(folder / "rgb.txt"), rgb, "rgb")
    write_file_list(str(folder / "depth.txt"), depth, "depth")
    write_camera_yaml(str(folder / "camera.yaml"), CameraIntrinsics(10.0, 10.0, 3.5, 2.5, w, h))
    good = [i for i, d in enumerate(damages) if d == "ok"]
    try:
        check = validate_sequence(str(folder), depth_range=(0.1, 6.0))
    except BadFrameError:
        raise AssertionError("a per-frame error escaped in report mode")
    except InputError as exc:
        event("rejected")
        assert "\n" not in str(exc) and "no frame to run on" in str(exc)
        assert damages[0] != "ok"
        if len(damages) <= 9:  # every frame was checked
            assert not good
        return
    event("accepted")
    assert good, "a sequence without a usable frame was accepted"
    assert set(check.bad_indices) <= {i for i, d in enumerate(damages) if d != "ok"}
    kinds = {"missing_rgb": "missing", "truncated_depth": "corrupt", "depth_8bit": "format", "colour_16bit": "format",
             "zero_depth": "empty_depth", "saturated_depth": "empty_depth"}
    assert all(e.kind == kinds[damages[e.index]] for e in check.bad_frames)
    # Missing files are found for every frame (stat only), whatever was decoded.
    assert {i for i, d in enumerate(damages) if d == "missing_rgb"} <= set(check.bad_indices)


# ---- config ---------------------------------------------------------------------------------

KEYS = all_keys()
YAML_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**20, 10**20), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20), st.lists(st.one_of(st.text(max_size=5), st.integers()), max_size=3),
    st.sampled_from(["auto", "dvo", "person", "2020-13-45", "1e-3", "yes", "~", "[", "{a: 1}", "&a x", "*a"]),
)


def yaml_for(mapping) -> str:
    import yaml

    return yaml.safe_dump(mapping, allow_unicode=True)


def _value_like(dotted: str):
    """Values of the right kind for a key (its default, nearby numbers, its choices) or any value."""
    section, name = dotted.split(".")
    cfg = DynSlamConfig()
    default = getattr(getattr(cfg, section), name)
    f = next(f for f in dataclasses.fields(getattr(cfg, section)) if f.name == name)
    options = [st.just(default), YAML_VALUES]
    if isinstance(default, bool):
        options.append(st.booleans())
    elif isinstance(default, int):
        options.append(st.integers(-5, 10**4))
    elif isinstance(default, float):
        options.append(st.floats(-1.0, 2.0 * default + 10.0))
    if "choices" in f.metadata:
        options.append(st.sampled_from(f.metadata["choices"]))
    return st.one_of(options)


def near_valid_config():
    """Real sections and keys (some misspelt), values of the right kind or random."""
    real = st.sampled_from(KEYS).flatmap(lambda k: st.tuples(st.just(k), _value_like(k)))
    misspelt = st.tuples(st.one_of(st.sampled_from(KEYS).map(lambda k: k[:-1]), st.text(max_size=8)), YAML_VALUES)

    def nest(pairs):
        out: dict = {}
        for dotted, value in pairs:
            section, _, name = dotted.partition(".")
            if name:
                inner = out.setdefault(section, {})
                if isinstance(inner, dict):
                    inner[name] = value
            else:
                out[section] = value
        return out

    return st.lists(st.one_of(real, real, real, misspelt), max_size=6).map(nest)


def check_config_result(cfg: DynSlamConfig) -> None:
    # Whatever loads must dump and load back to the same config (the run folder relies on it).
    assert config_from_yaml(dump_config(cfg)) == cfg
    for section in dataclasses.fields(cfg):
        for f in dataclasses.fields(getattr(cfg, section.name)):
            value = getattr(getattr(cfg, section.name), f.name)
            if isinstance(value, float):
                assert math.isfinite(value)


@FUZZ
@given(text=st.one_of(st.text(max_size=200), near_valid_config().map(yaml_for),
                      text_file(st.sampled_from(["input:", "  camera:", "run:", "  threads:", "- ", "{", "}",
                                                 "[", ":", "&a", "*a", "!!python/object", "? ", "'", '"']) | NUMBERS)))
def test_config_yaml_loads_or_raises_dynslam_error(text):
    try:
        cfg = config_from_yaml(text)
    except DynSlamError as exc:
        event("rejected")
        assert "\n" not in str(exc)
        return
    event("parsed")
    check_config_result(cfg)


@FUZZ
@given(override=st.one_of(
    st.text(max_size=60),
    st.tuples(st.sampled_from(KEYS), st.text(max_size=20)).map(lambda p: f"{p[0]}={p[1]}"),
    st.tuples(st.sampled_from(KEYS), YAML_VALUES.map(repr)).map(lambda p: f"{p[0]}={p[1]}"),
    st.sampled_from(KEYS).flatmap(lambda k: _value_like(k).map(lambda v: f"{k}={v}")),
    st.tuples(st.sampled_from(KEYS), NUMBERS).map(lambda p: f"{p[0]}={p[1]}"),
))
def test_set_strings_load_or_raise_dynslam_error(override):
    try:
        cfg = load_config(None, [override])
    except DynSlamError as exc:
        event("rejected")
        assert "\n" not in str(exc)
        return
    event("parsed")
    check_config_result(cfg)


# ---- association ------------------------------------------------------------------------------

@FUZZ
@given(first=st.lists(st.integers(0, 300), max_size=40, unique=True),
       second=st.lists(st.integers(0, 300), max_size=40, unique=True),
       scale=st.sampled_from([0.001, 0.005, 1.0 / 30.0]), max_difference=st.sampled_from([0.0, 0.005, 0.02, 0.1]),
       offset=st.sampled_from([0.0, 0.003, -0.02]))
def test_associate_equals_tums_rule(first, second, scale, max_difference, offset):
    # Integer ticks times a step: many equal differences, so ties must break exactly as TUM's.
    try:
        from tests.test_io import tum_associate_reference
    except ImportError:  # pragma: no cover - tests/ itself on sys.path
        from test_io import tum_associate_reference
    from dynslam.io.tum import associate

    a = np.array(sorted(first), dtype=float) * scale
    b = np.array(sorted(second), dtype=float) * scale
    pairs = associate(a, b, max_difference, offset)
    assert [(a[i], b[j]) for i, j in pairs] == tum_associate_reference(list(a), list(b), max_difference, offset)
