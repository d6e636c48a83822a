"""DINOv2 weight files: layouts, bad files, and hostile `.pth` archives (crafted pickles inside a
zip, as `torch.save` lays it out) refused with one line naming the file and the tensor."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from dinov2_support import (TINY, RawTensor, official_to_transformers, random_official, state_dict_pickle,
                            write_pth, write_pth_archive, write_tiny_files)
from halo_jax.data.episode import write_episode
from halo_jax.errors import InputError
from halo_jax.nn.dinov2 import Dinov2Config
from halo_jax.nn.dinov2_weights import MAX_TENSOR_ELEMENTS, load_encoder, read_pth


@pytest.fixture(scope="module")
def tiny_files(tmp_path_factory):
    return write_tiny_files(tmp_path_factory.mktemp("dinov2_weights"))


# ----------------------------------------------------------------------------------------------
# layouts
# ----------------------------------------------------------------------------------------------

def test_layouts_agree_and_the_switch_overrides(tiny_files, tmp_path):
    from safetensors.numpy import save_file

    root, sd, images = tiny_files
    a = np.asarray(load_encoder(root / "tiny.pth", arch=TINY, pos_interp="transformers")(images))
    b = np.asarray(load_encoder(root / "model.safetensors", arch=TINY)(images))
    np.testing.assert_allclose(a, b, atol=1e-5)
    c = np.asarray(load_encoder(root / "tiny.pth", arch=TINY)(images))  # auto -> official
    assert np.abs(a - c).max() > 1e-3
    # transformers-5 native names (q_proj/k_proj/v_proj/o_proj) and a model-with-head prefix.
    native = {}
    for k, v in official_to_transformers(sd).items():
        k = (k.replace("attention.attention.query", "attention.q_proj")
              .replace("attention.attention.key", "attention.k_proj")
              .replace("attention.attention.value", "attention.v_proj")
              .replace("attention.output.dense", "attention.o_proj"))
        native["dinov2." + k] = v
    native["classifier.weight"] = np.zeros((3, 64), np.float32)
    save_file(native, str(tmp_path / "model.safetensors"))
    d = np.asarray(load_encoder(tmp_path, arch=TINY)(images))  # a directory holding model.safetensors
    np.testing.assert_allclose(d, b, atol=1e-6)


# ----------------------------------------------------------------------------------------------
# bad weight files
# ----------------------------------------------------------------------------------------------

def test_missing_empty_and_foreign_files(tmp_path):
    with pytest.raises(InputError, match="no such weights file"):
        load_encoder(tmp_path / "nope.pth")
    (tmp_path / "empty.pth").write_bytes(b"")
    with pytest.raises(InputError, match="empty.pth: empty weights file"):
        load_encoder(tmp_path / "empty.pth")
    (tmp_path / "notes.txt").write_text("hello, I am not a checkpoint\n")
    with pytest.raises(InputError, match="notes.txt: neither"):
        load_encoder(tmp_path / "notes.txt")
    with pytest.raises(InputError, match="without model.safetensors"):
        load_encoder(tmp_path)
    with pytest.raises(InputError, match="pos_interp"):
        load_encoder(tmp_path / "nope.pth", pos_interp="bilinear")
    with pytest.raises(InputError, match="arch"):
        load_encoder(tmp_path / "nope.pth", arch="vitg14")


def test_truncated_and_malicious_pth(tiny_files, tmp_path):
    root, _, _ = tiny_files
    raw = (root / "tiny.pth").read_bytes()
    (tmp_path / "cut.pth").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="cut.pth: cannot read torch checkpoint"):
        load_encoder(tmp_path / "cut.pth", arch=TINY)
    # A pickle that calls os.system must be refused, not run.
    evil = b"\x80\x02cos\nsystem\nX\x04\x00\x00\x00true\x85R."
    with zipfile.ZipFile(tmp_path / "evil.pth", "w") as z:
        z.writestr("archive/data.pkl", evil)
    with pytest.raises(InputError, match="evil.pth: .*unsupported object os.system"):
        load_encoder(tmp_path / "evil.pth", arch=TINY)


def test_wrong_shapes_name_the_file_and_key(tiny_files, tmp_path):
    root, sd, _ = tiny_files
    with pytest.raises(InputError, match=r"tiny.pth: pos_embed has shape \(1, 26, 32\), "
                                         r"expected \(1, 1 \+ M\*M, 384\) for vits14"):
        load_encoder(root / "tiny.pth")  # tiny weights, ViT-S architecture
    bad = dict(sd)
    bad["blocks.1.mlp.fc1.weight"] = bad["blocks.1.mlp.fc1.weight"][:100]
    write_pth(tmp_path / "bad.pth", bad)
    with pytest.raises(InputError, match=r"bad.pth: blocks.1.mlp.fc1.weight has shape \(100, 32\)"):
        load_encoder(tmp_path / "bad.pth", arch=TINY)
    missing = {k: v for k, v in sd.items() if k != "blocks.0.ls1.gamma"}
    write_pth(tmp_path / "missing.pth", missing)
    with pytest.raises(InputError, match="missing.pth: missing blocks.0.ls1.gamma"):
        load_encoder(tmp_path / "missing.pth", arch=TINY)
    deeper = random_official(Dinov2Config("d3", 32, 3, 2))
    write_pth(tmp_path / "deeper.pth", deeper)
    with pytest.raises(InputError, match="deeper.pth: 3 blocks, expected 2"):
        load_encoder(tmp_path / "deeper.pth", arch=TINY)
    write_pth(tmp_path / "other.pth", {"fc.weight": np.zeros((2, 2), np.float32)})
    with pytest.raises(InputError, match="other.pth: not a DINOv2 state dict"):
        load_encoder(tmp_path / "other.pth", arch=TINY)


# ----------------------------------------------------------------------------------------------
# hostile .pth archives: every tensor checked against its storage before it is viewed
# ----------------------------------------------------------------------------------------------

F32 = np.arange(16, dtype=np.float32).tobytes()  # storage "0": 16 float32 elements


def _one(tensor: RawTensor, storages=None, key="cls_token"):
    storages = {"0": F32} if storages is None else storages
    return state_dict_pickle({key: tensor}, storages), storages


def _builtin_global():
    pkl, st = _one(RawTensor("0", 0, (4,), (1,)))
    return pkl.replace(b"ctorch._utils\n_rebuild_tensor_v2\n", b"cbuiltins\neval\n", 1), st


def _build_on_tensor():
    # BUILD (`b`) right after the tensor's REDUCE: tries to set the rebuilt object's state.
    pkl, st = _one(RawTensor("0", 0, (4,), (1,)))
    return pkl.replace(b"tRu.", b"tR}bu.", 1), st


def _two_views_of_one_storage():
    t = {"a": RawTensor("0", 0, (16,), (1,)), "b": RawTensor("0", 0, (4, 4), (4, 1))}
    return state_dict_pickle(t, {"0": F32}), {"0": F32}


HOSTILE = {
    # name: (pickle and storages, message)
    "stride_past_storage": (_one(RawTensor("0", 0, (4, 4), (2 ** 40, 1))),
                            r"tensor cls_token: offset 0, sizes \(4, 4\) and strides \(1099511627776, 1\) reach"),
    "offset_past_storage": (_one(RawTensor("0", 4096, (16,), (1,))), r"tensor cls_token: offset 4096.*storage of 16"),
    "offset_at_end_0d": (_one(RawTensor("0", 16, (), ())), r"tensor cls_token: offset 16, sizes \(\).*reach element 16"),
    "2^50_elements": (_one(RawTensor("0", 0, (2 ** 25, 2 ** 25), (0, 0))), rf"1125899906842624 elements \(at most {MAX_TENSOR_ELEMENTS}\)"),
    "overlapping_view": (_one(RawTensor("0", 0, (8, 8), (1, 1))), r"64 elements from a storage of 16 \(an overlapping view\)"),
    "negative_stride": (_one(RawTensor("0", 15, (16,), (-1,))), r"tensor cls_token: strides \(-1,\) are not"),
    "negative_size": (_one(RawTensor("0", 0, (-4,), (1,))), r"tensor cls_token: sizes \(-4,\) are not"),
    "negative_offset": (_one(RawTensor("0", -8, (4,), (1,))), r"tensor cls_token: storage offset -8 is not"),
    "bool_offset": (_one(RawTensor("0", True, (4,), (1,))), r"tensor cls_token: storage offset True is not"),
    "rank_mismatch": (_one(RawTensor("0", 0, (4, 4), (1,))), r"tensor cls_token: 2 sizes but 1 strides"),
    "too_many_dims": (_one(RawTensor("0", 0, (1,) * 9, (1,) * 9)), r"tensor cls_token: 9 dimensions"),
    "declared_numel_wrong": (_one(RawTensor("0", 0, (4,), (1,), numel=1 << 40)),
                             r"tensor cls_token: storage 0: 64 bytes, but 1099511627776 elements"),
    "missing_storage": (_one(RawTensor("7", 0, (4,), (1,), numel=4)), r"tensor cls_token: storage 7: no record"),
    "unknown_storage_type": (_one(RawTensor("0", 0, (4,), (1,), storage_type="EvilStorage")),
                             r"unsupported object torch.EvilStorage"),
    "non_tensor_global": (_builtin_global(), r"unsupported object builtins.eval"),
    "state_on_tensor": (_build_on_tensor(), r"unsupported state for TensorRef"),
    "more_than_the_storages": (_two_views_of_one_storage(), r"tensor b: the tensors hold more elements than"),
}


def _write_hostile(path, case: str) -> str:
    (pkl, storages), match = HOSTILE[case]
    write_pth_archive(path, pkl, storages)
    return match


@pytest.mark.parametrize("case", sorted(HOSTILE))
def test_hostile_pth_is_refused_naming_file_and_tensor(tmp_path, case):
    match = _write_hostile(tmp_path / "bad.pth", case)
    with pytest.raises(InputError, match=r"bad.pth: .*" + match):
        read_pth(str(tmp_path / "bad.pth"))


def test_compressed_records_are_refused(tmp_path):
    pkl, storages = _one(RawTensor("0", 0, (16,), (1,)))
    write_pth_archive(tmp_path / "deflated.pth", pkl, storages, compression=zipfile.ZIP_DEFLATED)
    with pytest.raises(InputError, match="deflated.pth: compressed data.pkl"):
        read_pth(str(tmp_path / "deflated.pth"))


def test_well_formed_views_read_exactly(tmp_path):
    """What the checks must still accept: offsets, transposed strides, 0-d and empty tensors,
    several tensors sharing one storage without overlap, one tensor under two keys."""
    flat = np.arange(16, dtype=np.float32)
    t = {"tail": RawTensor("0", 12, (4,), (1,)),
         "head_t": RawTensor("0", 0, (3, 4), (1, 3)),  # a transposed (4, 3) block: elements 0..11
         "scalar": RawTensor("1", 0, (), ()),
         "empty": RawTensor("1", 0, (0, 5), (5, 1))}
    storages = {"0": flat.tobytes(), "1": np.float32(7.5).tobytes()}
    write_pth_archive(tmp_path / "ok.pth", state_dict_pickle(t, storages), storages)
    sd = read_pth(str(tmp_path / "ok.pth"))
    np.testing.assert_array_equal(sd["tail"], [12, 13, 14, 15])
    np.testing.assert_array_equal(sd["head_t"], flat[:12].reshape(4, 3).T)
    assert sd["scalar"].shape == () and sd["scalar"] == 7.5
    assert sd["empty"].shape == (0, 5)
    assert all(v.flags.writeable and v.flags.owndata for v in sd.values())


def _tiny_episode(path):
    image = np.full((32, 48, 3), 120, np.uint8)
    return write_episode(path, stamps=np.zeros(1), pose=np.zeros((1, 3)), v=np.ones(1), omega=np.zeros(1),
                         images=[image], meta={"source": "test"})


# What crashed the unchecked reader (a segfault, a heap read into cls_token, a MemoryError) and a
# foreign global, as `halo-jax features` in a fresh interpreter so that a crash fails the test
# (each case starts one; the other cases are the library test above).
CLI_CASES = ["stride_past_storage", "offset_past_storage", "2^50_elements", "non_tensor_global"]


@pytest.mark.parametrize("case", CLI_CASES)
def test_features_command_refuses_hostile_pth(tmp_path, bad_input, case):
    ep = _tiny_episode(tmp_path / "ep")
    match = _write_hostile(tmp_path / "bad.pth", case)
    bad_input.check(["features", ep, "--weights", tmp_path / "bad.pth", "--no-progress"],
                    inputs=[tmp_path / "bad.pth"], outputs=[ep], match=r"bad.pth: .*" + match,
                    subprocess_run=True)
