"""storage.store on a local disk (the object-store side runs against moto in test_object_store)."""

from pathlib import Path

from fleetdata.storage.store import Store, is_remote, local_path, tree_signature


def test_locations_tell_local_from_remote(tmp_path: Path):
    assert is_remote("s3://bucket/build") and is_remote("memory://x")
    assert not is_remote(tmp_path) and not is_remote(f"file://{tmp_path}") and not is_remote("build/demo")
    assert local_path(f"file://{tmp_path}/b") == tmp_path / "b"
    assert Store(f"file://{tmp_path}/b").local == tmp_path / "b"


def test_a_local_store_writes_lists_and_signs_files(tmp_path: Path):
    store = Store(tmp_path / "build")
    assert store.find() == {} and store.top_level_files() == [] and store.signature("a/x.bin") is None
    store.write_bytes("a/x.bin", b"12345")
    assert store.read_bytes("a/x.bin") == b"12345" and not list((tmp_path / "build/a").glob(".*.tmp"))
    assert store.signature("a/x.bin")[0] == 5
    outside = tmp_path / "made" / "y.bin"
    outside.parent.mkdir()
    outside.write_bytes(b"abc")
    assert store.put_file(outside, "b/y.bin") == store.signature("b/y.bin")
    store.write_bytes("top.json", b"{}")
    assert list(store.find()) == ["a/x.bin", "b/y.bin", "top.json"] and list(store.find("b")) == ["b/y.bin"]
    assert store.top_level_files() == ["top.json"]
    assert store.create_exclusive(".lock", b"me") and not store.create_exclusive(".lock", b"other")
    assert store.read_bytes(".lock") == b"me"
    store.get_files(["a/x.bin", "b/y.bin"], tmp_path / "copy")
    assert (tmp_path / "copy/b/y.bin").read_bytes() == b"abc"
    before = tree_signature(tmp_path / "build")
    store.rm("b/y.bin")
    assert store.exists("a/x.bin") and not store.exists("b/y.bin") and tree_signature(tmp_path / "build") != before
    assert tree_signature(tmp_path / "nothing") is None
