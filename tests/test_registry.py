"""The model registry: numbering, references, aliases, corruption, crashes, concurrency, cache, no pickle."""

from __future__ import annotations

import os
import pickle
import re
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from comat_core.config import EnvSpec, ModelConfig
from comat_core.errors import ArtifactError, InvalidRequest, ModelNotFound, RegistryError
from comat_core.registry import ModelRef, Registry, open_registry, parse_ref

REPO = Path(__file__).resolve().parents[1]


def make_artifact(path: Path, seed: int = 0, size: int = 16, metrics: dict[str, float] | None = None) -> Path:
    """A real, loadable artifact directory of a tiny seeded COMAT (``n_embd`` = ``size``); ``seed`` varies the
    content."""
    from helpers import tiny_config, tiny_model
    from servers import tiny_spec

    from comat_core.artifact import save_artifact
    from comat_core.tokenizer import Tokenizer

    config = tiny_config(n_embd=size)
    rng = np.random.default_rng(seed)
    tok = Tokenizer.fit(rng.normal(size=(200, 2, config.transition_dim)), config.obs_dim, config.act_dim,
                        config.n_bins)
    return save_artifact(path, tiny_model(config, seed), tok, tiny_spec(),
                         metrics=metrics if metrics is not None else {"val_loss": 1.5})


def fake_loader(manifest: dict[str, Any], weights: bytes, device: str) -> dict[str, Any]:
    return {"manifest": manifest, "weights": weights, "device": device}


@pytest.fixture
def reg(tmp_path: Path) -> Registry:
    registry = open_registry(tmp_path / "home")
    registry.loader = fake_loader
    return registry


def blob_files(tmp_path: Path) -> list[str]:
    return sorted(os.listdir(tmp_path / "home" / "registry" / "blobs"))


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("m", ModelRef("m")),
        ("m:3", ModelRef("m", version=3)),
        ("m@production", ModelRef("m", alias="production")),
        ("2-halfcheetah.medium_v2", ModelRef("2-halfcheetah.medium_v2")),
    ],
)
def test_parse_ref(text: str, expected: ModelRef) -> None:
    assert parse_ref(text) == expected
    assert str(parse_ref(text)) == text


@pytest.mark.parametrize("text", ["", "m:", "m:0", "m:x", "m@", "m:1@a", "m@a:1", "-m", "a b", "m/1"])
def test_parse_ref_rejects(text: str) -> None:
    with pytest.raises(InvalidRequest, match="invalid model reference"):
        parse_ref(text)


def test_home_comes_from_comat_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COMAT_HOME", str(tmp_path / "elsewhere"))
    open_registry().publish(make_artifact(tmp_path / "a"), "m")
    assert (tmp_path / "elsewhere" / "registry" / "index.sqlite").is_file()


def test_publish_numbers_versions_and_detects_identical_content(reg: Registry, tmp_path: Path) -> None:
    a, b = make_artifact(tmp_path / "a", 0), make_artifact(tmp_path / "b", 1)
    assert reg.publish(a, "m").version == 1
    assert reg.publish(b, "m").version == 2
    again = reg.publish(a, "m", aliases=["production"], tags={"k": "v"})
    assert (again.version, again.aliases, again.tags) == (1, ("production",), {"k": "v"})
    assert reg.publish(a, "other").version == 1  # numbering is per name; the blobs are shared
    assert len(blob_files(tmp_path)) == 4
    assert [v.version for v in reg.versions("m")] == [1, 2]
    assert reg.resolve("m:1").metrics == {"val_loss": 1.5}  # seeded from the manifest


def test_publish_refuses_bad_artifacts(reg: Registry, tmp_path: Path) -> None:
    art = make_artifact(tmp_path / "a")
    (art / "model.safetensors").write_bytes(b"not the weights the manifest names")
    with pytest.raises(ArtifactError, match="manifest says"):
        reg.publish(art, "m")
    (art / "manifest.json").write_text('{"format": "other/9"}')
    with pytest.raises(ArtifactError, match="unknown artifact format"):
        reg.publish(art, "m")
    with pytest.raises(ArtifactError, match=r"missing model\.safetensors, manifest\.json"):
        reg.publish(tmp_path / "a" / "..", "m")
    with pytest.raises(InvalidRequest, match="invalid model name"):
        reg.publish(make_artifact(tmp_path / "b"), "bad name")
    assert reg.list_models() == []


def test_bare_name_is_default_alias_else_newest(reg: Registry, tmp_path: Path) -> None:
    for seed in range(3):
        reg.publish(make_artifact(tmp_path / f"a{seed}", seed), "m")
    assert reg.resolve("m").version == 3
    reg.set_alias("m", "default", 2)
    assert reg.resolve("m").version == 2
    reg.remove_alias("m", "default")
    assert reg.resolve("m").version == 3


def test_a_client_resolves_references_as_the_registry_does(reg: Registry, tmp_path: Path) -> None:
    """The registry and a client reading a server's model document (the REST ``GET /v1/models/{name}`` body)
    apply the one rule of ``comat_wire.models``: every reference picks the same version, or none in both."""
    from comat_wire.models import resolve_remote

    for seed in range(3):
        reg.publish(make_artifact(tmp_path / f"a{seed}", seed), "m", aliases=["prod"] if seed == 1 else ())

    def document() -> dict[str, Any]:
        versions = reg.versions("m")
        return {"name": "m", "aliases": {a: v.version for v in versions for a in v.aliases},
                "versions": [v.to_dict() for v in versions]}

    refs = ["m", "m:1", "m:3", "m:4", "m@prod", "m@default", "m@nope"]
    for default in (None, 1):
        if default is not None:
            reg.set_alias("m", "default", default)
        for ref in refs:
            try:
                want: int | None = reg.resolve(ref).version
            except ModelNotFound:
                want = None
            try:
                got: int | None = resolve_remote(document(), ref)
            except ModelNotFound:
                got = None
            assert got == want, (ref, default)


def test_resolutions_are_cached_until_anything_is_committed(
    reg: Registry, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A served plan resolves its model reference on every request: the answer is kept until the index changes,
    and a move by another process (another connection) is seen at once."""
    for seed in range(2):
        reg.publish(make_artifact(tmp_path / f"a{seed}", seed), "m", aliases=["prod"] if seed == 0 else ())
    reads: list[tuple[str, int]] = []
    real = reg.index.get_version
    monkeypatch.setattr(reg.index, "get_version", lambda name, v: (reads.append((name, v)), real(name, v))[1])
    assert [reg.resolve("m@prod").version for _ in range(5)] == [1] * 5
    assert len(reads) == 1
    other = subprocess.run(  # another process moves the alias
        [sys.executable, "-c", "import sys; from comat_core.registry import open_registry; "
         "open_registry(sys.argv[1]).set_alias('m', 'prod', 2)", str(tmp_path / "home")],
        capture_output=True, text=True, cwd=REPO)
    assert other.returncode == 0, other.stderr
    assert reg.resolve("m@prod").version == 2 and len(reads) == 2
    reg.set_alias("m", "prod", 1)  # and a move through this registry
    before = len(reads)
    assert [reg.resolve("m@prod").version for _ in range(3)] == [1] * 3
    assert len(reads) == before + 1


def test_unknown_names_versions_and_aliases(reg: Registry, tmp_path: Path) -> None:
    reg.publish(make_artifact(tmp_path / "a"), "m", aliases=["staging"])
    with pytest.raises(ModelNotFound, match="no model named 'nope'"):
        reg.resolve("nope")
    with pytest.raises(ModelNotFound, match=r"model 'm' has no version 7 \(versions: 1\)"):
        reg.resolve("m:7")
    with pytest.raises(ModelNotFound, match=r"model 'm' has no alias 'production' \(aliases: staging\)"):
        reg.resolve("m@production")
    with pytest.raises(ModelNotFound, match="has no version 4"):
        reg.set_alias("m", "production", 4)
    with pytest.raises(ModelNotFound):
        reg.versions("nope")


def test_delete_refused_under_alias_and_numbers_never_reused(reg: Registry, tmp_path: Path) -> None:
    a, b = make_artifact(tmp_path / "a", 0), make_artifact(tmp_path / "b", 1)
    reg.publish(a, "m", aliases=["production"])
    reg.publish(b, "m")
    reg.publish(b, "copy")
    with pytest.raises(RegistryError, match="m@production"):
        reg.delete("m:1")
    with pytest.raises(RegistryError, match="exact version"):
        reg.delete("m")
    reg.delete("m:2")
    assert len(blob_files(tmp_path)) == 4  # m:2's blobs are still used by copy:1
    reg.set_alias("m", "production", 1)
    assert reg.publish(make_artifact(tmp_path / "c", 2), "m").version == 3
    with pytest.raises(ModelNotFound):
        reg.resolve("m:2")
    assert reg.verify() == []


def test_tags_and_metrics_after_publish(reg: Registry, tmp_path: Path) -> None:
    reg.publish(make_artifact(tmp_path / "a"), "m", aliases=["production"], metrics={"score": 1})
    reg.tag("m@production", "stage", "approved")
    found = reg.add_metrics("m:1", {"eval_return": 4770.5})
    assert found.tags == {"stage": "approved"}
    assert found.metrics == {"val_loss": 1.5, "score": 1.0, "eval_return": 4770.5}
    with pytest.raises(InvalidRequest, match="finite number"):
        reg.add_metrics("m", {"bad": float("nan")})


def test_corrupt_blob_detected_on_load_and_by_verify(reg: Registry, tmp_path: Path) -> None:
    found = reg.publish(make_artifact(tmp_path / "a"), "m")
    blob = tmp_path / "home" / "registry" / "blobs" / found.weights_sha256
    data = bytearray(blob.read_bytes())
    data[-1] ^= 0xFF
    blob.write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match=f"weights blob {found.weights_sha256} is corrupt"):
        reg.load("m")
    assert any("corrupt" in p for p in reg.verify())
    blob.unlink()
    with pytest.raises(ArtifactError, match="missing"):
        reg.load("m:1")
    assert any("missing" in p for p in reg.verify())


def test_cache_loads_each_content_once_across_threads(reg: Registry, tmp_path: Path) -> None:
    calls: list[str] = []

    def slow_loader(manifest: dict[str, Any], weights: bytes, device: str) -> object:
        calls.append(device)
        time.sleep(0.05)
        return object()

    reg.loader = slow_loader
    reg.publish(make_artifact(tmp_path / "a"), "m", aliases=["production"])
    reg.publish(make_artifact(tmp_path / "a"), "twin")  # same content, other name: same cache entry
    results: list[object] = []
    threads = [
        threading.Thread(target=lambda r=r: results.append(reg.load(r)))
        for r in ["m", "m@production", "m:1", "twin", "twin:1"] * 2
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == ["cpu"]
    assert len({id(r) for r in results}) == 1


_PUBLISHER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from comat_core.registry import open_registry
    home, go, name, *artifacts = sys.argv[1:]
    while not Path(go).exists():
        time.sleep(0.005)
    reg = open_registry(home)
    for art in artifacts:
        print(reg.publish(art, name).version)
    """
)


def test_concurrent_publishers_number_without_gaps(tmp_path: Path) -> None:
    home, go = tmp_path / "home", tmp_path / "go"
    shared = make_artifact(tmp_path / "shared", 999)
    procs = []
    for p in range(4):
        arts = [str(make_artifact(tmp_path / f"p{p}-{i}", 10 * p + i)) for i in range(5)] + [str(shared)]
        cmd = [sys.executable, "-c", _PUBLISHER, str(home), str(go), "m", *arts]
        procs.append(
            subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        )
    time.sleep(0.3)
    go.touch()
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [err for _, err in outs]
    reg = open_registry(home)
    versions = reg.versions("m")
    assert [v.version for v in versions] == list(range(1, 22))  # 20 distinct + the shared one once
    assert len({v.weights_sha256 for v in versions}) == 21
    shared_versions = {int(out.split()[-1]) for out, _ in outs}
    assert len(shared_versions) == 1  # every publisher of identical content got the same version
    assert reg.verify() == []


_CRASHER = textwrap.dedent(
    """
    import os, signal, sys
    import comat_core.registry.local_blobs as lb
    from comat_core.registry import open_registry
    from comat_core.registry.sqlite_index import SQLiteIndex
    home, art, point = sys.argv[1:]
    reg = open_registry(home)

    def die(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGKILL)

    if point == "mid-write":
        lb._CHUNK = 256
        real_fdopen = os.fdopen

        class HalfWriter:
            def __init__(self, fh):
                self.fh, self.n = fh, 0
            def write(self, data):
                self.n += 1
                if self.n == 3:
                    self.fh.write(data[: len(data) // 2]); self.fh.flush(); die()
                return self.fh.write(data)
            def __getattr__(self, attr):
                return getattr(self.fh, attr)
            def __enter__(self):
                return self
            def __exit__(self, *exc):
                return self.fh.__exit__(*exc)

        lb.os.fdopen = lambda *a, **k: HalfWriter(real_fdopen(*a, **k))
    elif point == "before-rename":
        lb.os.replace = die
    elif point == "before-commit":
        real_insert = SQLiteIndex._insert
        def insert_then_die(conn, new):
            real_insert(conn, new)
            die()
        SQLiteIndex._insert = staticmethod(insert_then_die)
    reg.publish(art, "m")
    """
)


@pytest.mark.parametrize("point", ["mid-write", "before-rename", "before-commit"])
def test_killed_publisher_leaves_no_visible_version(tmp_path: Path, point: str) -> None:
    home = tmp_path / "home"
    reg = open_registry(home)
    reg.publish(make_artifact(tmp_path / "first", 0), "m")
    art = make_artifact(tmp_path / "second", 1, size=256)  # a few MB: the crash points fall mid-write
    proc = subprocess.run(
        [sys.executable, "-c", _CRASHER, str(home), str(art), point],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == -9, proc.stderr
    assert reg.verify() == []
    assert [v.version for v in reg.versions("m")] == [1]
    assert reg.resolve("m").version == 1
    reg.gc(older_than_s=0)
    assert set(blob_files(tmp_path)) == reg.index.referenced_blobs()
    assert reg.publish(art, "m").version == 2  # the killed publish consumed no number
    assert reg.verify() == []


def test_registry_sources_never_unpickle() -> None:
    sources = [*(REPO / "comat_core" / "registry").glob("*.py"), REPO / "comat_core" / "cli" / "registry.py"]
    for path in sources:
        text = path.read_text()
        assert not re.search(r"^\s*(import|from)\s+(pickle|marshal|dill|joblib)\b", text, re.M), path
        assert "torch.load(" not in text and "numpy.load(" not in text and "np.load(" not in text, path


def _tiny_artifact(out: Path) -> Path:
    import torch

    from comat_core.artifact import save_artifact
    from comat_core.model import COMAT
    from comat_core.tokenizer import Tokenizer

    spec = EnvSpec(name="tiny", n_agents=2, obs_dim=3, act_dim=2)
    config = ModelConfig.for_env(spec, n_embd=16, n_layer=1, n_head=2, n_bins=8, context_len=2, horizon=1)
    torch.manual_seed(0)
    columns = np.random.default_rng(0).standard_normal((64, 2, config.transition_dim)).astype(np.float32)
    tokenizer = Tokenizer.fit(columns, obs_dim=3, act_dim=2, n_bins=8)
    return save_artifact(out, COMAT(config), tokenizer, spec, metrics={"val_loss": 2.0})


def test_load_real_model_through_cache_without_unpickling(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import torch

    art = _tiny_artifact(tmp_path / "art")

    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("something tried to unpickle")

    for target, attr in ((pickle, "load"), (pickle, "loads"), (pickle, "Unpickler"), (torch, "load")):
        monkeypatch.setattr(target, attr, refuse)
    reg = open_registry(tmp_path / "home")
    found = reg.publish(art, "tiny", aliases=["production"])
    loaded = reg.load("tiny@production")
    assert not loaded.model.training
    assert loaded.env_spec.n_agents == 2 and loaded.model.config.n_embd == 16
    assert loaded.manifest["weights_sha256"] == found.weights_sha256
    assert reg.load("tiny:1") is loaded
    assert reg.cache.misses == 1 and reg.cache.hits == 1
