"""Security basics: checkpoints load only as safetensors + JSON (no pickle execution); paths from parameters stay
inside the run folder (``vivla_ros.core.paths``)."""

from __future__ import annotations

import json
import os
import pickle
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vivla_ros.core.paths import PathRefused, check_readable_dir, check_readable_file, resolve_inside


# ------------------------------------------------------------------------------------------ checkpoints
class _Payload:
    """Unpickling this creates the marker folder: proof that pickle code ran."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (self.marker,))


def _good_config(path):
    path.write_text(json.dumps({"format": "vivla-checkpoint", "version": 1, "config": {}, "meta": {}}))


@pytest.mark.parametrize("writer", ["pickle", "torch_save"])
def test_pickle_named_safetensors_is_refused_without_running_code(tmp_path, writer):
    from models.checkpoint import CheckpointError, load_checkpoint

    marker = tmp_path / "pwned"
    ck = tmp_path / "ck"
    ck.mkdir()
    _good_config(ck / "config.json")
    if writer == "pickle":
        (ck / "model.safetensors").write_bytes(pickle.dumps({"w": _Payload(str(marker))}))
    else:
        import torch

        torch.save({"w": _Payload(str(marker))}, ck / "model.safetensors")
    # sanity: the file really runs code when unpickled the unsafe way (this is what must never happen on load)
    probe = tmp_path / "probe"
    if writer == "pickle":
        pickle.loads(pickle.dumps(_Payload(str(probe))))
        assert probe.is_dir()
        probe.rmdir()
    with pytest.raises(CheckpointError, match="corrupt or not a safetensors"):
        load_checkpoint(ck)
    assert not marker.exists(), "loading a checkpoint executed pickle code"


def test_safetensors_header_lies_are_refused(tmp_path):
    from models.checkpoint import CheckpointError, load_checkpoint

    ck = tmp_path / "ck"
    ck.mkdir()
    _good_config(ck / "config.json")
    cases = {
        "huge_header_len": struct.pack("<Q", 1 << 60) + b"{}",
        "header_not_json": struct.pack("<Q", 4) + b"\xff\xfe\x00\x01",
        "offsets_past_end": struct.pack("<Q", 60)
        + json.dumps({"w": {"dtype": "F32", "shape": [1000, 1000], "data_offsets": [0, 4000000]}}).encode().ljust(60)
        + b"1234",
        "empty": b"",
        "eight_bytes": b"\x00" * 8,
    }
    for name, data in cases.items():
        (ck / "model.safetensors").write_bytes(data)
        with pytest.raises(CheckpointError):
            load_checkpoint(ck)


@pytest.mark.parametrize(
    "doc",
    [
        {"format": "vivla-checkpoint", "version": "one", "config": {}},
        {"format": "vivla-checkpoint", "version": [1], "config": {}},
        {"format": "vivla-checkpoint", "version": 99, "config": {}},
        {"format": "vivla-checkpoint", "config": []},
        [1, 2, 3],
        "just a string",
    ],
)
def test_hostile_config_json_gives_a_checkpoint_error(tmp_path, doc):
    import torch

    from models.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

    save_checkpoint(tmp_path, {"w": torch.zeros(2)}, {})
    (tmp_path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path)


def test_checkpoint_module_never_unpickles():
    """The checkpoint loader's source uses neither pickle nor torch.load (a guard against regressions)."""
    import inspect

    import models.checkpoint as ck

    src = inspect.getsource(ck)
    assert "torch.load(" not in src and "import pickle" not in src and "pickle.load" not in src


# ------------------------------------------------------------------------------------------ paths
def test_resolve_inside_accepts_inside_and_refuses_escapes(tmp_path):
    root = tmp_path / "run"
    (root / "bags").mkdir(parents=True)
    assert resolve_inside("bags/a", root) == (root / "bags" / "a").resolve()
    assert resolve_inside(root / "bags", root) == (root / "bags").resolve()
    assert resolve_inside(".", root) == root.resolve()
    for bad in ("../x", "bags/../../x", str(tmp_path / "other"), "/etc/passwd", "/", "~/.bashrc"):
        with pytest.raises(PathRefused, match="outside the run folder"):
            resolve_inside(bad, root)
    for bad in ("", "   ", "a\x00b", "x" * 5000):
        with pytest.raises(PathRefused):
            resolve_inside(bad, root)


def test_resolve_inside_follows_symlinks(tmp_path):
    root = tmp_path / "run"
    root.mkdir()
    outside = tmp_path / "secret"
    outside.mkdir()
    (root / "link").symlink_to(outside)
    with pytest.raises(PathRefused, match="outside the run folder"):
        resolve_inside("link/out.db3", root)
    (root / "loop").symlink_to(root / "loop")
    with pytest.raises(PathRefused):
        resolve_inside("loop/x", root)
    # a symlink that stays inside is fine and comes back resolved
    (root / "inner").mkdir()
    (root / "alias").symlink_to(root / "inner")
    assert resolve_inside("alias/f", root) == (root / "inner" / "f").resolve()


def test_check_readable_file(tmp_path):
    f = tmp_path / "f.bin"
    f.write_bytes(b"x" * 100)
    assert check_readable_file(f, 100) == f.resolve()
    with pytest.raises(PathRefused, match="more than the limit"):
        check_readable_file(f, 99)
    with pytest.raises(PathRefused, match="does not exist"):
        check_readable_file(tmp_path / "nope", 100)
    with pytest.raises(PathRefused, match="is a folder"):
        check_readable_file(tmp_path, 100)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(PathRefused, match="not a regular file"):
        check_readable_file(fifo, 100)
    with pytest.raises(PathRefused, match="not a regular file"):
        check_readable_file("/dev/zero", 100)
    if os.geteuid() != 0:  # root reads everything
        f.chmod(0)
        with pytest.raises(PathRefused, match="not readable"):
            check_readable_file(f, 100)
    with pytest.raises(ValueError):
        check_readable_file(f, 0)
    assert check_readable_dir(tmp_path) == tmp_path.resolve()
    with pytest.raises(PathRefused):
        check_readable_dir(f)


_segment = st.sampled_from(["..", ".", "a", "b", "", "~", "..."]) | st.text(
    alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00/"), max_size=8
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(parts=st.lists(_segment, min_size=1, max_size=8), absolute=st.booleans())
def test_resolve_inside_property(tmp_path, parts, absolute):
    """Whatever path text comes in: either refused with PathRefused, or the result lies inside the root."""
    root = tmp_path / "run"
    root.mkdir(exist_ok=True)
    text = ("/" if absolute else "") + "/".join(parts)
    try:
        p = resolve_inside(text, root)
    except PathRefused as exc:
        assert exc.reason
        return
    r = root.resolve()
    assert p == r or r in p.parents
    assert p.is_absolute() and ".." not in p.parts


# ------------------------------------------------------------------------------------------ paths in nodes
def test_ingest_demo_file_parameter_is_confined(ros_context, tmp_path, monkeypatch):
    """demo_file set at run time (a parameter anyone on the domain may set): traversal, symlinks out of the
    allowed root, devices, FIFOs and missing files are refused with a reason; the node keeps its old value."""
    monkeypatch.setenv("ROS_DOMAIN_ID", str(150 + (os.getpid() + 7) % 80))
    from rclpy.parameter import Parameter

    from vivla_ros.nodes.ingest_node import IngestNode

    root = tmp_path / "run"
    root.mkdir()
    outside = tmp_path / "secret.mp4"
    outside.write_bytes(b"\x00" * 100)
    (root / "link.mp4").symlink_to(outside)
    os.mkfifo(root / "fifo.mp4")
    node = IngestNode(
        context=ros_context,
        parameter_overrides={"allowed_root": str(root), "preprocess": "identity", "encoder": "image"},
    )
    try:
        for bad in (
            "../secret.mp4",
            str(outside),
            str(root / "link.mp4"),
            "/dev/zero",
            str(root / "fifo.mp4"),
            str(root / "missing.mp4"),
            "x" * 5000,
            "a\x01b",
        ):
            res = node.set_parameters([Parameter("demo_file", value=bad)])[0]
            assert not res.successful and res.reason, bad
        assert node.get_parameter("demo_file").value == ""
    finally:
        node.destroy_node()
