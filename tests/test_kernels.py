"""The native CPU kernels: their build and cache, each entry point against a torch reference, and the native
stepper's plans against the pure-torch stepper and the naive reference."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers import agent_states, plan_results, planner_model

from comat_core.artifact import LoadedModel
from comat_core.planning import kernels
from comat_core.planning.planner import Planner, PlannerConfig, plan_bytes
from comat_core.planning.steppers import CachedStepper, KernelStepper, supports

LIB = kernels.load()
REQUIRED = os.environ.get("COMAT_REQUIRE_KERNELS", "").lower() in ("1", "true", "yes")
"""COMAT_REQUIRE_KERNELS=1: the native stepper, the default CPU path, must load here; its tests fail, never skip."""
needs_kernels = pytest.mark.skipif(LIB is None and not REQUIRED,
                                   reason=f"native kernels unavailable: {kernels.status()}")


def test_the_native_stepper_loads_where_it_is_required() -> None:
    if not REQUIRED:
        pytest.skip("COMAT_REQUIRE_KERNELS is not set")
    assert LIB is not None, f"the native stepper did not load: {kernels.status()}"
TILE = 16


@pytest.fixture
def fresh_kernels(monkeypatch: pytest.MonkeyPatch, tmp_path):  # type: ignore[no-untyped-def]
    """Forget the loaded library for one test (and build into a temporary cache), restoring it afterwards."""
    monkeypatch.setenv("COMAT_KERNEL_CACHE", str(tmp_path / "kernels"))
    kernels.reset()
    yield tmp_path / "kernels"
    monkeypatch.undo()
    kernels.reset()
    kernels.load()


# ------------------------------------------------------------------------------------------ build and fallback
def test_the_installed_library_loads_without_a_compiler(fresh_kernels, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """``pip install`` compiles the library (setup.py); at run time it needs no C compiler, and builds nothing."""
    if not kernels.INSTALLED.exists():
        if REQUIRED:
            pytest.fail(f"no installed library at {kernels.INSTALLED}: the install did not compile it")
        pytest.skip("the package was installed without its compiled kernel")
    assert kernels.built_from(kernels.INSTALLED) == kernels.build.source_hash()  # installed from these sources
    monkeypatch.setenv("CC", "no-such-compiler-here")
    lib = kernels.load()
    assert lib is not None and lib.path == kernels.INSTALLED, kernels.status()
    assert kernels.status().startswith("loaded installed")
    assert not fresh_kernels.exists()  # nothing built


def test_library_is_built_once_then_loaded_from_its_cache(fresh_kernels, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("COMAT_KERNELS", "build")  # as in a checkout whose sources changed since the install
    if kernels.load() is None and not REQUIRED:
        pytest.skip(kernels.status())
    built = list(fresh_kernels.glob("token_step-*.so"))
    assert len(built) == 1 and "built here" in kernels.status(), kernels.status()
    assert kernels.built_from(built[0]) == kernels.build.source_hash()
    stamp = built[0].stat().st_mtime_ns
    kernels.reset()
    assert kernels.load() is not None
    assert [p.stat().st_mtime_ns for p in fresh_kernels.glob("*.so")] == [stamp]  # not rebuilt


def test_disabled_kernels_fall_back_to_torch(fresh_kernels, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("COMAT_KERNELS", "off")
    assert kernels.load() is None and "disabled" in kernels.status()
    loaded = _loaded()
    assert not Planner(loaded).native
    with pytest.raises(RuntimeError, match="native kernels requested"):
        Planner(loaded, native=True)
    cfg = PlannerConfig(precision="fp32", beam_width=4, horizon=1, seed=0)
    plans = Planner(loaded).plan([agent_states(loaded.model.config, 2)], cfg)
    assert len(plans[0].agents) == 2


def test_a_library_of_another_interface_is_refused(fresh_kernels, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """The binding mirrors the C Model by hand: a library that speaks another interface version, or whose Model
    has another size, is not called into; the planner falls back to torch."""
    if kernels.load() is None and not REQUIRED:
        pytest.skip(kernels.status())
    kernels.reset()
    monkeypatch.setattr(kernels, "ABI", kernels.ABI + 1)
    assert kernels.load() is None and f"expects interface {kernels.ABI}" in kernels.status()
    assert not Planner(_loaded()).native


def test_missing_compiler_is_reported(fresh_kernels, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    monkeypatch.setenv("COMAT_KERNELS", "build")
    monkeypatch.setenv("CC", "no-such-compiler-here")
    assert kernels.load() is None
    assert "no C compiler" in kernels.status()


def test_a_cpu_level_the_machine_lacks_is_refused(fresh_kernels, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    if kernels.load() is None and not REQUIRED:
        pytest.skip(kernels.status())
    monkeypatch.setenv("COMAT_KERNEL_VARIANT", "no-such-level")
    kernels.reset()
    assert kernels.load() is None and "COMAT_KERNEL_VARIANT=no-such-level" in kernels.status()


def test_a_blas_that_is_not_the_reference_interface_is_refused(fresh_kernels, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """``COMAT_BLAS`` names the library whose ``sgemm_`` the kernel calls; one without it is refused with the
    reason, and the planner runs in torch."""
    if kernels.load() is None and not REQUIRED:
        pytest.skip(kernels.status())
    import ctypes.util

    libm = ctypes.util.find_library("m")
    assert libm is not None
    monkeypatch.setenv("COMAT_BLAS", libm)
    kernels.reset()
    assert kernels.load() is None and "has no sgemm_" in kernels.status()


@needs_kernels
@pytest.mark.parametrize("level", ["v4", "v3", "base"])
def test_every_cpu_level_plans_as_the_torch_stepper(level: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Each CPU level the library holds and this CPU runs gives the torch stepper's plans (up to float rounding);
    the best one is what runs by default, the others are what other machines run."""
    if level not in kernels.runnable():
        pytest.skip(f"this CPU does not run level {level} (runs {kernels.runnable()})")
    loaded = _loaded(n_agents=3)
    cfg = PlannerConfig(precision="fp32", beam_width=6, horizon=2, seed=3)
    states = [agent_states(loaded.model.config, h, seed=h) for h in (0, 2)]
    want = plan_results(Planner(loaded, native=False).plan(states, cfg))
    monkeypatch.setenv("COMAT_KERNEL_VARIANT", level)
    kernels.reset()
    try:
        assert kernels.load() is not None and kernels.load().variant == level  # type: ignore[union-attr]
        got = plan_results(Planner(loaded, native=True).plan(states, cfg))
    finally:
        monkeypatch.undo()
        kernels.reset()
    np.testing.assert_allclose(got[0], want[0], atol=1e-5)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-4)


@needs_kernels
def test_where_the_library_is_slower_the_planner_prefers_torch(monkeypatch: pytest.MonkeyPatch) -> None:
    """At a level the library is slower than torch at (x86-64's SSE2 baseline), plans go to the torch stepper
    unless the caller asks for the native one; COMAT_KERNEL_VARIANT naming a level counts as asking."""
    import dataclasses

    lib = kernels.load()
    assert lib is not None
    loaded = _loaded()
    monkeypatch.setitem(kernels._state, "kernels", dataclasses.replace(lib, preferred=False))
    assert not Planner(loaded).native
    assert Planner(loaded, native=True).native
    monkeypatch.setitem(kernels._state, "kernels", lib)
    assert Planner(loaded).native == lib.preferred
    assert lib.preferred == (kernels.preferred_at(lib.variant) or "COMAT_KERNEL_VARIANT" in os.environ)


def test_the_native_stepper_is_preferred_at_every_level_but_the_x86_baseline() -> None:
    assert kernels.preferred_at("v4", "x86_64") and kernels.preferred_at("v3", "x86_64")
    assert not kernels.preferred_at("base", "x86_64")
    assert kernels.preferred_at("base", "aarch64")  # the only level there


# ------------------------------------------------------------------------------------------ entry points
def _tiled(keys: torch.Tensor) -> torch.Tensor:
    """(..., cap, hd) position-major keys -> the library's tiles (..., cap // 16, hd, 16), same storage size."""
    *lead, cap, hd = keys.shape
    return keys.reshape(*lead, cap // TILE, TILE, hd).transpose(-1, -2).contiguous()


def _ptr(t: torch.Tensor) -> int:
    return t.data_ptr()


@needs_kernels
@pytest.mark.parametrize("level", [name for name, _ in kernels.build.variants()] + ["dispatch"])
def test_the_library_compiles_without_a_warning(level: str) -> None:
    import shutil
    import subprocess

    compiler = shutil.which(os.environ.get("CC", "cc"))
    if compiler is None:
        pytest.skip("no C compiler here (the installed library needs none)")
    flags = dict(kernels.build.variants()).get(level, [])
    source = kernels.build.SOURCES[1 if level == "dispatch" else 0]
    done = subprocess.run([compiler, *kernels.build.COMMON, *flags, f"-DCOMAT_VARIANT={level}", "-Werror",
                           "-fsyntax-only", str(source)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("hd", [16, 32, 64])  # the head sizes of the bundled model, the paper's, and a wider one
@pytest.mark.parametrize(("groups", "per_group", "expand", "t0", "nb", "ne"),
                         [(2, 12, 2, 20, 17, 3), (3, 5, 1, 33, 6, 0), (1, 16, 2, 1, 0, 1), (2, 9, 1, 16, 1, 0)])
def test_step_attention_matches_a_reference(dtype, hd, groups, per_group, expand, t0, nb, ne) -> None:  # type: ignore[no-untyped-def]
    assert LIB is not None
    g = torch.Generator().manual_seed(t0 * 7 + nb)
    heads = 2
    d, rows, write_exp = heads * hd, groups * per_group, int(expand > 1 or ne > 0)
    cap_p, cap_b, cap_e = -(-t0 // TILE) * TILE, 32, 5
    qkv = torch.randn(rows, 3 * d, generator=g).to(dtype)
    pk = torch.randn(groups, heads, cap_p, hd, generator=g).to(dtype)
    pv = torch.randn(groups, heads, cap_p, hd, generator=g).to(dtype)
    p_bias = torch.zeros(groups, cap_p)
    p_bias[:, t0:] = -math.inf
    p_bias[0, : t0 // 3] = -math.inf  # padded history of the first group
    beams = rows // expand
    bk = torch.randn(beams, heads, cap_b, hd, generator=g).to(dtype)
    bv = torch.randn(beams, heads, cap_b, hd, generator=g).to(dtype)
    ek = torch.randn(rows, heads, cap_e, hd, generator=g).to(dtype)
    ev = torch.randn(rows, heads, cap_e, hd, generator=g).to(dtype)
    bias = torch.zeros(cap_b + 2 * TILE)
    bias[4] = -math.inf  # a reward-to-go position is never attended
    out = torch.empty(rows, d, dtype=dtype)
    bk_tiled, pk_tiled = _tiled(bk), _tiled(pk)  # kept alive while the library reads them
    rc = LIB.step_attention(
        rows, heads, hd, per_group, expand, int(dtype == torch.bfloat16), _ptr(qkv), _ptr(out), _ptr(pk_tiled),
        _ptr(pv), _ptr(p_bias), t0, cap_p, _ptr(bk_tiled), _ptr(bv), _ptr(bias), nb, cap_b, _ptr(ek), _ptr(ev),
        _ptr(bias) + 4 * nb, ne, cap_e, write_exp, 1 / math.sqrt(hd),
    )
    assert rc == 0
    # Reference: write the new keys/values, then one softmax over prefix + beam + expansion keys per row.
    q, k, v = qkv.float().view(rows, 3, heads, hd).unbind(1)
    bk_ref, bv_ref, ek_ref, ev_ref = bk.float().clone(), bv.float().clone(), ek.float().clone(), ev.float().clone()
    if write_exp:
        ek_ref[:, :, ne - 1], ev_ref[:, :, ne - 1] = k, v
    else:
        bk_ref[:, :, nb - 1], bv_ref[:, :, nb - 1] = k, v
    group, beam = torch.arange(rows) // per_group, torch.arange(rows) // expand
    keys = torch.cat([pk.float()[group, :, :t0], bk_ref[beam, :, :nb], ek_ref[:, :, :ne]], dim=2)
    values = torch.cat([pv.float()[group, :, :t0], bv_ref[beam, :, :nb], ev_ref[:, :, :ne]], dim=2)
    key_bias = torch.cat([p_bias[group, None, :t0].expand(rows, heads, t0), bias[:nb].expand(rows, heads, nb),
                          bias[nb : nb + ne].expand(rows, heads, ne)], dim=2)
    weights = ((q[:, :, None] * keys).sum(-1) / math.sqrt(hd) + key_bias).softmax(-1)
    expected = (weights[..., None] * values).sum(2).reshape(rows, d)
    tol = 2e-2 if dtype == torch.bfloat16 else 1e-5
    torch.testing.assert_close(out.float(), expected, rtol=tol, atol=tol)
    if write_exp:  # the new token's key and value were written where the next token will read them
        torch.testing.assert_close(ek.float(), ek_ref)
    else:
        torch.testing.assert_close(_tiled(bk_ref.to(dtype)), bk_tiled)


@needs_kernels
def test_entry_points_reject_bad_sizes_without_writing() -> None:
    assert LIB is not None
    buf = torch.zeros(4096)
    p = _ptr(buf)
    assert LIB.step_attention(4, 2, 8, 4, 1, 0, p, p, p, p, p, 3, 16, p, p, p, 1, 16, p, p, p, 0, 5, 0, 1.0) == -1
    dst = torch.zeros(2, 1, 1, 16, 16)
    index = torch.tensor([0, 5])  # row 5 of a 2-row source
    before = dst.clone()
    src = torch.ones(2, 2, 1, 16, 16)
    assert LIB.gather(_ptr(dst), _ptr(src), _ptr(index), 2, 1, 1, 16, 4, 2, 16, 2, 16, 0, 3, 0, 0) == -1
    assert torch.equal(dst, before)


@needs_kernels
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("width", [48, 128])  # any width, and one the library keeps in registers
def test_add_layer_norm_matches_torch(dtype: torch.dtype, width: int) -> None:
    assert LIB is not None
    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(7, width, generator=g).to(dtype), torch.randn(7, width, generator=g).to(dtype)
    w, b = torch.randn(width, generator=g).to(dtype), torch.randn(width, generator=g).to(dtype)
    out = torch.empty_like(x)
    expected_x = x + y
    expected = F.layer_norm(expected_x, (width,), w, b)
    assert LIB.add_layer_norm(7, width, int(dtype == torch.bfloat16), _ptr(x), _ptr(y), _ptr(w), _ptr(b),
                              _ptr(out), 1e-5) == 0
    assert torch.equal(x, expected_x)
    tol = 1e-2 if dtype == torch.bfloat16 else 1e-5
    torch.testing.assert_close(out.float(), expected.float(), rtol=tol, atol=tol)


# ------------------------------------------------------------------------------------------ the native stepper
def assert_plans_agree(got: tuple[np.ndarray, np.ndarray], want: tuple[np.ndarray, np.ndarray]) -> None:
    """Native and torch plans of the same request, (actions, predicted returns) per planned agent.

    Their products round differently (docs/planner.md), so two beams the search scores alike up to that rounding
    may come out in either order: what holds on every CPU level is that each path's best beam scores what the
    other's does, and that the actions agree except where such a tie was broken apart (one agent at most here)."""
    np.testing.assert_allclose(got[1], want[1], rtol=1e-4, atol=1e-5)
    differ = ~np.isclose(np.asarray(got[0], float), np.asarray(want[0], float), atol=1e-5).reshape(len(got[1]), -1)
    assert differ.any(axis=1).sum() <= 1, (got[0], want[0])


def _loaded(n_agents: int = 2, discrete: bool = False, context: str = "attention", **overrides: object) -> LoadedModel:
    """A small model the native stepper takes (head size 16)."""
    sizes: dict[str, object] = {"n_embd": 32, **overrides}
    return planner_model(n_agents, discrete, context, perturb=True, **sizes)


@needs_kernels
@pytest.mark.parametrize(("n_embd", "n_head"), [(64, 2), (128, 2)])  # head sizes 32 and 64
def test_native_search_equals_torch_at_wider_heads(n_embd: int, n_head: int) -> None:
    loaded = _loaded(2, n_embd=n_embd, n_head=n_head)
    native, torch_only = Planner(loaded, native=True), Planner(loaded, native=False)
    requests = [agent_states(loaded.model.config, 3, seed=1), agent_states(loaded.model.config, 1, seed=2)]
    cfg = PlannerConfig(precision="fp32", beam_width=6, horizon=2, seed=3, decoding="bin")
    got, want = plan_results(native.plan(requests, cfg)), plan_results(torch_only.plan(requests, cfg))
    assert_plans_agree(got, want)


@needs_kernels
@pytest.mark.parametrize(("n_agents", "discrete", "context"),
                         [(2, False, "attention"), (3, True, "attention"), (2, False, "mlp"), (1, False, "none")])
@pytest.mark.parametrize(("beam_width", "horizon"), [(1, 0), (5, 1), (18, 2)])
def test_native_search_equals_torch_and_naive(n_agents, discrete, context, beam_width, horizon) -> None:  # type: ignore[no-untyped-def]
    loaded = _loaded(n_agents, discrete, context)
    native, torch_only = Planner(loaded, native=True), Planner(loaded, native=False)
    assert native.native and not torch_only.native
    cfg_m = loaded.model.config
    requests = [agent_states(cfg_m, 3, seed=1), agent_states(cfg_m, 1, seed=2)]  # one with a short history
    for decoding in ("bin", "expectation"):
        cfg = PlannerConfig(precision="fp32", beam_width=beam_width, horizon=horizon, seed=7,
                            decoding=decoding)  # type: ignore[arg-type]
        got = plan_results(native.plan(requests, cfg))
        for other in (torch_only.plan(requests, cfg), torch_only.plan(requests, cfg.replace(mode="naive"))):
            want = plan_results(other)
            assert_plans_agree(got, want)


def _encoded(planner: Planner, model, agents):  # type: ignore[no-untyped-def]
    """One request's rows, its prefix pass (embeddings, cache) and its agents' contexts, as a plan starts."""
    from comat_core.planning.request import encode_rows

    rows = encode_rows(planner.loaded, [agents], model.config.horizon)
    emb, cache = model.prefix(rows.prefix, rows.agent, rows.step_valid, capacity=rows.prefix.shape[1])
    return rows, emb, cache, planner._contexts(model, emb, rows.step_valid, 1)


@needs_kernels
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_native_steps_give_the_torch_steppers_logits(precision: str) -> None:
    """Token by token, through an expansion, a reorder and the next step, both steppers agree."""
    loaded = _loaded(2)
    planner = Planner(loaded, native=True)
    model = planner._model(precision)
    assert supports(model)
    rows, emb, cache, ctx = _encoded(planner, model, agent_states(model.config, 3))
    width, e = 4, 2
    args = (model, rows.prefix, rows.agent, rows.step_valid, (emb, cache), ctx, width * e, 40, e)
    steppers = [CachedStepper(*args), KernelStepper(*args)]
    tol = 5e-2 if precision == "bf16" else 1e-4
    g = torch.Generator().manual_seed(0)
    pos = rows.prefix.shape[1]
    first = [s.first_logits(width * e) for s in steppers]
    torch.testing.assert_close(first[1], first[0])
    n = 2 * width * e
    for k in range(4):  # the first step's action, reward and reward-to-go tokens on W * E rows per agent
        tokens = torch.randint(0, 8, (n,), generator=g)
        outs = [s.step(tokens, pos + k, ctx) for s in steppers]
        torch.testing.assert_close(outs[1].float(), outs[0].float(), rtol=tol, atol=tol)
    keep = torch.cat([torch.randperm(width * e, generator=g)[:width] + a * width * e for a in range(2)])
    for s in steppers:
        s.select(keep)
    for k in range(4, 9):  # observation tokens on the W kept beams
        tokens = torch.randint(0, 8, (2 * width,), generator=g)
        outs = [s.step(tokens, pos + k, ctx) for s in steppers]
        torch.testing.assert_close(outs[1].float(), outs[0].float(), rtol=tol, atol=tol)


@needs_kernels
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_a_top1_run_equals_its_tokens_stepped_one_by_one(precision: str) -> None:
    """The observation tokens of a search step in one native call give bit for bit the tokens and logits of one
    step per token with an argmax between, whatever chunks of rows the call goes through."""
    loaded = _loaded(3)
    planner = Planner(loaded, native=True)
    model = planner._model(precision)
    cfg = model.config
    rows, emb, cache, ctx = _encoded(planner, model, agent_states(cfg, 3, seed=6))
    width, e, pos, n = 32, 2, rows.prefix.shape[1], cfg.obs_dim
    g = torch.Generator().manual_seed(1)
    keep = torch.cat([torch.randperm(width * e, generator=g)[:width] + a * width * e for a in range(3)])
    action = torch.randint(0, 8, (3 * width * e,), generator=g)

    def stepper() -> KernelStepper:  # an action token on every expansion, then the kept beams
        s = KernelStepper(model, rows.prefix, rows.agent, rows.step_valid, (emb, cache), ctx, width * e, 40, e)
        s.step(action, pos, ctx)
        s.select(keep)
        return s

    one_by_one = stepper()
    logits = one_by_one.step(action[keep] % 5, pos + 1, ctx)
    want = [action[keep] % 5]
    for k in range(1, n):
        want.append(logits.argmax(dim=-1))
        logits = one_by_one.step(want[-1], pos + 1 + k, ctx)
    for chunk in (None, 16, 32, 64, 96):  # the stepper's choice; half a group, one, two, all three (>= MIN_ROWS)
        run = stepper()
        if chunk is not None:
            run._chunk_rows = lambda n, c=chunk: c  # type: ignore[method-assign]
        tokens, last = run.top1_run(action[keep] % 5, pos + 1, n)
        torch.testing.assert_close(tokens, torch.stack(want, dim=1), rtol=0, atol=0)
        torch.testing.assert_close(last, logits, rtol=0, atol=0)
        assert run.beam_len == one_by_one.beam_len


@needs_kernels
def test_a_top1_run_rejects_chunks_that_split_groups_unevenly() -> None:
    loaded = _loaded(2)
    planner = Planner(loaded, native=True)
    model = planner._model("fp32")
    rows, emb, cache, _ = _encoded(planner, model, agent_states(model.config, 3, seed=6))
    s = KernelStepper(model, rows.prefix, rows.agent, rows.step_valid, (emb, cache), None, 8, 40, 1)
    s.expanding = False
    s._chunk_rows = lambda n: 3  # type: ignore[method-assign]  # neither a multiple nor a divisor of 8
    with pytest.raises(RuntimeError, match="token_run rejected"):
        s.top1_run(torch.zeros(16, dtype=torch.int64), rows.prefix.shape[1], 4)


@needs_kernels
def test_native_plans_do_not_depend_on_workers_or_batch() -> None:
    loaded = _loaded(3)
    one, two = Planner(loaded, native=True), Planner(loaded, native=True, workers=2)
    cfg = PlannerConfig(precision="fp32", beam_width=16, horizon=1, seed=3)
    agents = agent_states(loaded.model.config, 3, seed=5)
    alone = plan_results(one.plan([agents], cfg))
    crowd = plan_results(one.plan([agent_states(loaded.model.config, 2, seed=9), agents], cfg))
    np.testing.assert_array_equal(alone[0], crowd[0][3:])
    np.testing.assert_array_equal(alone[1], crowd[1][3:])
    in_threads = plan_results(two.plan([agents], cfg))
    np.testing.assert_array_equal(alone[0], in_threads[0])
    np.testing.assert_array_equal(alone[1], in_threads[1])


@needs_kernels
def test_bundled_model_plans_the_same_natively() -> None:
    from comat_core.artifact import load_artifact
    from comat_core.bundled import bundled_model_dir

    with bundled_model_dir() as path:
        assert path is not None
        loaded = load_artifact(path)
    assert supports(loaded.model)
    cfg = loaded.model.config
    agents = agent_states(cfg, cfg.context_len, seed=4)
    plan_cfg = PlannerConfig(precision="fp32", beam_width=16, horizon=1, seed=11, decoding="bin")
    native = plan_results(Planner(loaded, native=True).plan([agents], plan_cfg))
    reference = plan_results(Planner(loaded, native=False).plan([agents], plan_cfg))
    assert_plans_agree(native, reference)


@needs_kernels
def test_native_search_with_a_vocabulary_wider_than_the_mlp() -> None:
    """The head's product (rows x vocab) and the MLP's (rows x 4 n_embd) share one scratch buffer."""
    loaded = _loaded(2, n_embd=16, n_head=1, n_bins=80, n_layer=1)
    assert loaded.model.config.vocab_size > 4 * loaded.model.config.n_embd
    requests = [agent_states(loaded.model.config, 3, seed=4)]
    cfg = PlannerConfig(precision="fp32", beam_width=16, horizon=1, seed=2, decoding="bin")
    native = plan_results(Planner(loaded, native=True).plan(requests, cfg))
    reference = plan_results(Planner(loaded, native=False).plan(requests, cfg))
    assert_plans_agree(native, reference)


@needs_kernels
@pytest.mark.parametrize("discrete", [False, True])
def test_native_greedy_mode_equals_torch(discrete: bool) -> None:
    """COMAT-BC (argmax actions, one row per agent) through the native stepper."""
    loaded = _loaded(3, discrete)
    requests = [agent_states(loaded.model.config, 3, seed=6), agent_states(loaded.model.config, 2, seed=8)]
    cfg = PlannerConfig(precision="fp32", mode="greedy")
    native = plan_results(Planner(loaded, native=True).plan(requests, cfg))
    reference = plan_results(Planner(loaded, native=False).plan(requests, cfg))
    # The same tokens; the acted expectations up to the two paths' float rounding (1.5e-8 seen on AVX2).
    np.testing.assert_allclose(native[0], reference[0], rtol=0, atol=1e-6)
    np.testing.assert_allclose(native[1], reference[1], rtol=1e-4, atol=1e-5)


@needs_kernels
@pytest.mark.parametrize("planner", [
    {"beam_width": 8, "n_expand": 2, "horizon": 1},
    {"beam_width": 64, "n_expand": 4, "horizon": 1},
    {"mode": "greedy"},
])
def test_the_memory_estimate_bounds_the_search_buffers(planner: dict[str, object]) -> None:
    """The search's caches and scratch live in the thread's workspace (native stepper) and are what grows with
    the beam; the estimate holds them, and does not overstate them more than a few times."""
    loaded = planner_model(n_embd=32, n_head=2)
    search = Planner(loaded, native=True)
    cfg = PlannerConfig(seed=0, **planner)  # type: ignore[arg-type]
    search.plan([agent_states(loaded.config, h=2)], cfg)
    held = search._workspace().nbytes()
    estimate = plan_bytes(loaded.config, cfg, 2, 2)
    assert 0 < held <= estimate
    if cfg.mode != "greedy":
        assert estimate < 4 * held
