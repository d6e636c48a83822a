"""Bad inputs of annotate, export-reward, show-reward and grid, one table: each case is the
command, the damage, exit 2, exactly one stderr line naming the file or field, no traceback,
nothing written and the inputs unchanged (the `bad_input` fixture checks all of that).

The annotation server's HTTP refusals are in test_annotate_api.py (raw requests) and
test_annotate_browser.py (a real cross-origin page); the bundle loaders' library errors also
in test_export.py.
"""

from __future__ import annotations

import json
import shutil

import jax
import jax.numpy as jnp
import msgpack
import numpy as np
import pytest

from halo_jax.annotate.demo import synthetic_episode
from halo_jax.data.answers import ANSWERS_FILE, LOCK_FILE, QUESTIONS, Answers, SessionLock, write_answers
from halo_jax.export import export_reward
from halo_jax.nn.reward_model import RewardModel, RewardModelConfig

T = 6
HEADER = "frame,left,right,decelerate,accelerate,danger,corrective_v,corrective_omega\n"
TINY = RewardModelConfig(d_model=16, num_heads=2, num_layers=1, mlp_dim=32, head_hidden=(16, 16))


@pytest.fixture(scope="module")
def template(tmp_path_factory):
    return synthetic_episode(tmp_path_factory.mktemp("ep") / "episode", num_frames=T, image_hw=(60, 80))


@pytest.fixture
def ep(tmp_path, template):
    dst = tmp_path / "episode"
    shutil.copytree(template, dst)
    return dst


@pytest.fixture(scope="module")
def bundle_raw(tmp_path_factory):
    """A valid tiny reward bundle, as the msgpack dict, for the cases to damage."""
    # Shapes from eval_shape (no compute: running init op by op costs ~20 s on 2 cores), values
    # random: the loader checks names, shapes and finiteness, not what the numbers mean.
    f = jax.ShapeDtypeStruct((1, 256, 384), jnp.float16)
    a = jax.ShapeDtypeStruct((1, 25, 2), jnp.float32)
    shapes = jax.eval_shape(lambda f, a: RewardModel(TINY).init(jax.random.key(0), f, a), f, a)["params"]
    rng = np.random.default_rng(0)
    params = jax.tree.map(lambda s: rng.normal(size=s.shape).astype(np.float32), shapes)
    path = export_reward(tmp_path_factory.mktemp("b") / "r.msgpack", params, TINY)
    return msgpack.unpackb(path.read_bytes(), raw=False)


def _answers_json(frames) -> str:
    return json.dumps({"format": "halo-jax/answers", "version": 1, "num_frames": T,
                       "questions": list(QUESTIONS), "frames": frames})


_DANGER = {"frame": 2, "left": True, "right": True, "decelerate": True, "accelerate": True, "danger": True}


def _with_corrective(text: str) -> str:
    return _answers_json([dict(_DANGER, corrective="CORR")]).replace('"CORR"', text)


# Each case: (id, setup(tmp, ep) -> (argv, inputs, outputs), stderr regex).
def _import(name, content):
    def setup(tmp, ep):
        src = tmp / name
        if content is None:
            src.mkdir()
        elif isinstance(content, bytes):
            src.write_bytes(content)
        else:
            src.write_text(content)
        return ["annotate", ep, "--import", src], [ep, src], []
    return setup


def _stored(text):
    """The episode's own answers.json damaged (None: a directory in its place); then export."""
    def setup(tmp, ep):
        if text is None:
            (ep / ANSWERS_FILE).mkdir()
        else:
            (ep / ANSWERS_FILE).write_text(text)
        return ["annotate", ep, "--export", tmp / "out.csv"], [ep], [tmp / "out.csv"]
    return setup


def _serve_stored(text):
    def setup(tmp, ep):
        (ep / ANSWERS_FILE).write_text(text)
        return ["annotate", ep, "--port", "0"], [ep], []
    return setup


def _unknown_camera(tmp, ep):
    meta = json.loads((ep / "meta.json").read_text())
    meta["camera"] = "no_such_camera"
    (ep / "meta.json").write_text(json.dumps(meta))
    return ["annotate", ep, "--port", "0"], [ep], []


def _export_to_dir(tmp, ep):
    d = tmp / "out.json"
    d.mkdir()
    return ["annotate", ep, "--export", d], [ep, d], []


def _export_and_import_bad_target(tmp, ep):
    src = tmp / "in.csv"
    src.write_text(HEADER + "1,1,0,1,0,0,,\n")
    d = tmp / "out.csv"
    d.mkdir()
    return ["annotate", ep, "--import", src, "--export", d], [ep, src, d], []


ANNOTATE_CASES = [
    ("import-a-directory", _import("in.csv", None), r"in\.csv: is a directory"),
    ("import-corrective-out-of-range", _import("in.csv", HEADER + "2,1,1,1,1,1,50,9\n"),
     r"in\.csv: line 2: corrective_v/corrective_omega: v 50 m/s outside the robots' limits"),
    ("import-corrective-1e400", _import("in.csv", HEADER + "2,1,1,1,1,1,1e400,0\n"),
     r"in\.csv: line 2: corrective_v/corrective_omega: expected finite numbers"),
    ("import-frame-400-digits", _import("in.csv", HEADER + "9" * 400 + ",1,1,1,1,1,,\n"),
     r"in\.csv: line 2: frame: expected an integer"),
    ("import-json-integer-corrective", _import("in.json", _with_corrective("[1" + "0" * 400 + ", 0]")),
     r"in\.json: invalid JSON: integer of 401 digits"),
    ("import-json-deep-nesting", _import("in.json", "[" * 60000 + "]" * 60000),
     r"in\.json: JSON nested too deeply"),
    ("import-json-nan", _import("in.json", _with_corrective("[NaN, 0]")),
     r"in\.json: invalid JSON: NaN is not a number JSON allows"),
    ("import-json-not-utf8", _import("in.json", b"\xff\xfe{}"), r"in\.json: not UTF-8"),
    ("stored-answers-a-directory", _stored(None), r"answers\.json: is a directory"),
    ("stored-answers-deep-nesting", _stored('{"frames": ' + "[" * 60000 + "]" * 60000 + "}"),
     r"answers\.json: JSON nested too deeply"),
    ("stored-answers-integer-corrective", _stored(_with_corrective("[1" + "0" * 400 + ", 0]")),
     r"answers\.json: invalid JSON: integer of 401 digits"),
    ("stored-answers-corrective-50-9", _stored(_with_corrective("[50, 9]")),
     r"answers\.json: frames\[0\]\.corrective: v 50 m/s outside"),
    ("stored-answers-huge-num-frames", _stored(_answers_json([]).replace(f'"num_frames": {T}', '"num_frames": 1e400')),
     r"answers\.json: num_frames: expected an integer"),
    ("serve-damaged-answers", _serve_stored(_with_corrective("[50, 9]")), r"answers\.json: frames\[0\]"),
    ("serve-unknown-camera", _unknown_camera, r"episode/meta\.json: camera: .*'no_such_camera'"),
    ("export-onto-a-directory", _export_to_dir, r"--export: .*out\.json is a directory"),
    ("import-then-export-onto-a-directory", _export_and_import_bad_target, r"--export: .*out\.csv is a directory"),
]


@pytest.mark.parametrize("setup, match", [c[1:] for c in ANNOTATE_CASES], ids=[c[0] for c in ANNOTATE_CASES])
def test_annotate_bad_input(bad_input, tmp_path, ep, setup, match):
    argv, inputs, outputs = setup(tmp_path, ep)
    bad_input.check(argv, inputs=inputs, outputs=outputs, match=match)
    assert not (ep / LOCK_FILE).exists()  # a refused command takes no lock in the episode


def test_second_server_on_an_episode_is_refused(bad_input, ep):
    """Another server holds the episode: the second `annotate` is one line, before it writes."""
    with SessionLock(ep, "pid 1 serving http://127.0.0.1:8765/"):
        bad_input.check(["annotate", ep, "--port", "0"], inputs=[ep],
                        match=r"annotate\.lock: the episode is already being annotated \(pid 1 serving "
                              r"http://127\.0\.0\.1:8765/\)")


def test_export_leaves_the_episode_untouched(tmp_path, ep, capsys, path_digest):
    """--export only reads: no answers.lock (nor anything else) appears in the input episode."""
    from halo_jax.cli import main

    a = Answers.empty(T)
    a.answered[1] = True
    a.answers[1] = [True, False, True, False, False]
    write_answers(ep, a)
    (ep / LOCK_FILE).unlink()  # left by that write; the export must not bring it back
    before = path_digest(ep)
    assert main(["annotate", str(ep), "--export", str(tmp_path / "out.csv")]) == 0
    assert path_digest(ep) == before and not (ep / LOCK_FILE).exists()
    assert (tmp_path / "out.csv").read_text().splitlines()[1] == "1,1,0,1,0,0,,"


def test_excel_csv_with_bom_is_imported(tmp_path, ep, capsys):
    """Excel's 'CSV UTF-8' starts with a byte-order mark and ends lines with CRLF."""
    from halo_jax.cli import main
    from halo_jax.data.answers import read_answers

    src = tmp_path / "excel.csv"
    src.write_bytes(b"\xef\xbb\xbf" + (HEADER + "3,1,0,0,1,1,0.5,-0.25\n").replace("\n", "\r\n").encode())
    assert main(["annotate", str(ep), "--import", str(src)]) == 0
    a = read_answers(ep, num_frames=T)
    assert a.answered.nonzero()[0].tolist() == [3]
    np.testing.assert_allclose(a.corrective[3], [0.5, -0.25])


# --- bundles ---------------------------------------------------------------------------------

def _first_kernel(params):
    """(group, name) of the first array in the tree: the path to damage."""
    node, path = params, []
    while set(node) != {"dtype", "shape", "data"}:
        k = sorted(node)[0]
        path.append(k)
        node = node[k]
    return path


def _set(tree, path, value):
    for k in path[:-1]:
        tree = tree[k]
    if value is _DELETE:
        del tree[path[-1]]
    else:
        tree[path[-1]] = value


_DELETE = object()


def _damage_param(kind):
    def damage(raw):
        path = _first_kernel(raw["params"])
        arr = raw["params"]
        for k in path:
            arr = arr[k]
        a = np.frombuffer(arr["data"], np.dtype(arr["dtype"])).reshape(arr["shape"]).copy()
        if kind == "nan":
            a.flat[0] = np.nan
            arr["data"] = a.tobytes()
        elif kind == "shape":
            b = np.zeros(a.shape[:-1] + (a.shape[-1] + 1,), a.dtype)
            arr.update(shape=list(b.shape), data=b.tobytes())
        elif kind == "missing":
            _set(raw["params"], path, _DELETE)
        elif kind == "extra":
            raw["params"]["intruder"] = dict(arr)
        elif kind == "short-data":
            arr["data"] = arr["data"][:-4]
        elif kind == "object-dtype":
            arr["dtype"] = "object"
        elif kind == "not-a-tree":
            raw["params"] = [1, 2, 3]
        return raw, "/".join(path)
    return damage


def _field(section, key, value):
    def damage(raw):
        if value is _DELETE:
            del raw[section][key]
        else:
            raw[section][key] = value
        return raw, key
    return damage


def _top(key, value):
    def damage(raw):
        if value is _DELETE:
            del raw[key]
        else:
            raw[key] = value
        return raw, key
    return damage


BUNDLE_CASES = [
    ("param-nan", _damage_param("nan"), r"params/{k}: 1 non-finite value"),
    ("param-wrong-shape", _damage_param("shape"), r"params/{k}: shape \(.*\), the config implies"),
    ("param-missing", _damage_param("missing"), r"params/.*: missing \(the config implies it\)"),
    ("param-extra", _damage_param("extra"), r"params/intruder: not a parameter of this model"),
    ("param-short-data", _damage_param("short-data"), r"params/{k}: data: \d+ bytes for shape"),
    ("param-object-dtype", _damage_param("object-dtype"), r"params/{k}: dtype: expected one of"),
    ("params-not-a-tree", _damage_param("not-a-tree"), r"params: corrupt parameter tree"),
    ("num-heads-0", _field("model", "num_heads", 0), r"model\.num_heads: expected an integer >= 1, got 0"),
    ("d-model-string", _field("model", "d_model", "16"), r"model\.d_model: expected an integer, got '16'"),
    ("dropout-string", _field("model", "head_dropout", "lots"), r"model\.head_dropout: expected a number"),
    ("dropout-out-of-range", _field("model", "head_dropout", 1.5), r"model\.head_dropout: expected a rate in \[0, 1\)"),
    ("head-hidden-strings", _field("model", "head_hidden", ["a"]), r"model\.head_hidden\[0\]: expected an integer"),
    ("mask-hw-three", _field("model", "mask_hw", [32, 32, 1]), r"model\.mask_hw: expected 2 values, got 3"),
    ("heads-not-dividing", _field("model", "num_heads", 3), r"model: d_model=16 is not divisible by num_heads=3"),
    ("aggregation-unknown", _field("model", "aggregation", "sum"), r"model: aggregation 'sum' is not one of"),
    ("camera-fx-string", _field("camera", "fx", "wide"), r"camera\.fx: expected a number, got 'wide'"),
    ("camera-missing-field", _field("camera", "fy", _DELETE), r"camera\.fy: missing"),
    ("camera-width-nan", _field("camera", "width", float("nan")), r"camera\.width: expected an integer"),
    ("grid-v-res-inf", _field("grid", "v_res", float("inf")), r"grid\.v_res: expected a finite number"),
    ("model-not-a-map", _top("model", [1, 2]), r"model: expected a mapping of fields"),
    ("params-missing", _top("params", _DELETE), r"params: missing"),
    ("version-string", _top("version", "one"), r"version: expected a positive integer, got 'one'"),
    ("meta-not-a-map", _top("meta", "x"), r"meta: expected a mapping"),
    ("wrong-format", _top("format", "halo-jax/policy-bundle"), r"not a halo-jax/reward-bundle file"),
]


@pytest.mark.parametrize("damage, match", [c[1:] for c in BUNDLE_CASES], ids=[c[0] for c in BUNDLE_CASES])
def test_damaged_reward_bundle(bad_input, tmp_path, ep, bundle_raw, damage, match):
    import copy
    raw, k = damage(copy.deepcopy(bundle_raw))
    bundle = tmp_path / "bad.msgpack"
    bundle.write_bytes(msgpack.packb(raw, use_bin_type=True))
    out = tmp_path / "frames.png"
    bad_input.check(["show-reward", bundle, ep, "--frames", "0", "--out", out], inputs=[bundle, ep],
                    outputs=[out], match=r"bad\.msgpack: " + match.replace("{k}", k))


def test_valid_bundle_passes_the_checks(tmp_path, bundle_raw):
    """The checks above refuse damage, not the bundles export_reward writes."""
    from halo_jax.export import read_reward_bundle
    path = tmp_path / "ok.msgpack"
    path.write_bytes(msgpack.packb(bundle_raw, use_bin_type=True))
    assert read_reward_bundle(path)["model"] == TINY


def _file(content):
    def setup(tmp, ep, bundle_bytes):
        p = tmp / "bad.msgpack"
        if content == "dir":
            p.mkdir()
        elif content == "truncated":
            p.write_bytes(bundle_bytes[: len(bundle_bytes) // 2])
        else:
            p.write_bytes(content)
        return p
    return setup


FILE_CASES = [
    ("truncated", _file("truncated"), r"bad\.msgpack: not a msgpack reward bundle \(.*\)"),
    ("not-msgpack", _file(b"PK\x03\x04 this is a zip, not msgpack"), r"bad\.msgpack: not a msgpack reward bundle"),
    ("deep-msgpack", _file(b"\x91" * 100000 + b"\xc0"), r"bad\.msgpack: not a msgpack reward bundle"),
    ("empty", _file(b""), r"bad\.msgpack: not a msgpack reward bundle"),
    ("a-directory", _file("dir"), r"bad\.msgpack: is a directory"),
]


@pytest.mark.parametrize("setup, match", [c[1:] for c in FILE_CASES], ids=[c[0] for c in FILE_CASES])
def test_broken_bundle_file(bad_input, tmp_path, ep, bundle_raw, setup, match):
    bundle = setup(tmp_path, ep, msgpack.packb(bundle_raw, use_bin_type=True))
    out = tmp_path / "frames.png"
    bad_input.check(["show-reward", bundle, ep, "--frames", "0", "--out", out], inputs=[bundle, ep],
                    outputs=[out], match=match)


def test_bundle_targets_that_are_directories(bad_input, tmp_path, ep, bundle_raw):
    bundle = tmp_path / "ok.msgpack"
    bundle.write_bytes(msgpack.packb(bundle_raw, use_bin_type=True))
    out_dir = tmp_path / "figs"
    out_dir.mkdir()
    bad_input.check(["show-reward", bundle, ep, "--frames", "0", "--out", out_dir], inputs=[bundle, ep, out_dir],
                    match=r"--out: .*figs is a directory")
    target = tmp_path / "reward.msgpack"
    target.mkdir()
    bad_input.check(["export-reward", tmp_path / "no-run", target], inputs=[target],
                    match=r"OUT: .*reward\.msgpack is a directory")


def test_library_export_onto_a_directory(tmp_path):
    from halo_jax.errors import InputError
    target = tmp_path / "r.msgpack"
    target.mkdir()
    with pytest.raises(InputError, match="is a directory"):
        export_reward(target, {"w": np.zeros(2, np.float32)}, TINY)


@pytest.mark.parametrize("argv, match", [
    (["grid", "--v", "nan"], r"--v: expected a finite number, got nan"),
    (["grid", "--v", "inf"], r"--v: expected a finite number, got inf"),
    (["grid", "--omega=-inf"], r"--omega: expected a finite number"),
])
def test_grid_refuses_non_finite_reference(bad_input, argv, match):
    bad_input.check(argv, match=match)


# --- a little fuzzing of bundles: flipped bytes give InputError (one line) or a valid bundle ---

from hypothesis import given, settings, strategies as st  # noqa: E402


@settings(max_examples=20)
@given(flips=st.lists(st.tuples(st.integers(0, 1499), st.integers(0, 255)), min_size=1, max_size=3))
def test_fuzz_bundle_bytes(tmp_path_factory, bundle_raw, flips):
    from halo_jax.errors import InputError
    from halo_jax.export import read_reward_bundle

    data = bytearray(msgpack.packb(bundle_raw, use_bin_type=True))
    for pos, byte in flips:  # the first 1500 bytes hold the format, the configs and the first names
        data[pos % len(data)] = byte
    path = tmp_path_factory.mktemp("fuzz") / "f.msgpack"
    path.write_bytes(bytes(data))
    try:
        read_reward_bundle(path)
    except InputError as err:
        assert "\n" not in str(err) and str(path) in str(err)
