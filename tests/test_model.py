"""The COMAT model: shapes, causality, the reward-to-go placeholder, context routing, KV cache, artifacts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import all_valid, random_tokens, tiny_config, tiny_model

from comat_core.artifact import (
    MANIFEST_FILE,
    WEIGHTS_FILE,
    load_artifact,
    load_model_from_bytes,
    read_manifest,
    save_artifact,
)
from comat_core.config import EnvSpec, ModelConfig
from comat_core.errors import ArtifactError
from comat_core.model import COMAT
from comat_core.tokenizer import Tokenizer
from comat_core.training.windows import column_weights, loss_mask

CONTEXTS = ["attention", "mlp", "none"]


def logits_of(model: COMAT, tokens: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    with torch.no_grad():
        logits, _ = model(tokens, all_valid(model.config, tokens.shape[0]) if valid is None else valid)
    return logits


def bump(tokens: torch.Tensor, agent: int, positions: list[int] | range, n_bins: int) -> torch.Tensor:
    """A copy of ``tokens`` (B, A, L) with agent ``agent``'s tokens at ``positions`` set to other values."""
    out = tokens.clone()
    idx = torch.as_tensor(list(positions))
    out[:, agent, idx] = (out[:, agent, idx] + 1 + torch.arange(len(idx)) % (n_bins - 1)) % n_bins
    return out


def history_positions(config: ModelConfig) -> range:
    return range(config.context_len * config.transition_dim)


def future_positions(config: ModelConfig) -> range:
    """Everything from o_{t_s} on: the tokens that are not history."""
    return range(config.context_len * config.transition_dim, config.block_size)


# ---------------------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("context", CONTEXTS)
@pytest.mark.parametrize("n_agents", [2, 4, 8])
def test_shapes(n_agents: int, context: str) -> None:
    config = tiny_config(n_agents, context=context)
    model = tiny_model(config)
    tokens = random_tokens(config, batch=3)
    logits, loss = model(tokens, all_valid(config, 3))
    assert logits.shape == (3, n_agents, config.block_size, config.vocab_size)
    assert loss.shape == () and torch.isfinite(loss)
    loss.backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    if context == "none":
        assert model.encoder is None and model.aggregator is None
    else:
        assert model.aggregator is not None
        assert model.aggregator.qkv.weight.grad is not None and model.aggregator.qkv.weight.grad.abs().sum() > 0


def test_discrete_actions_have_their_own_vocabulary() -> None:
    config = tiny_config(3, act_dim=1, n_actions=11, n_bins=5)
    model = tiny_model(config)
    tokens = random_tokens(config)
    logits = logits_of(model, tokens)
    assert logits.shape[-1] == 11
    c = config.transition_dim
    for p in range(config.block_size):
        predicts_action = (p + 1) % c == config.obs_dim
        finite = torch.isfinite(logits[0, 0, p])
        assert int(finite.sum()) == (11 if predicts_action else 5)


def test_wrong_token_shape_quotes_the_shape() -> None:
    config = tiny_config(2)
    model = tiny_model(config)
    with pytest.raises(ValueError, match=rf"expected shape \(B, 2, {config.block_size}\), got \(1, 3, "):
        model(torch.zeros(1, 3, config.block_size, dtype=torch.long), all_valid(config, 1))


def test_per_agent_embeddings_differ_and_other_parameters_are_shared() -> None:
    config = tiny_config(2, context="none")
    model = tiny_model(config)
    tokens = random_tokens(config, batch=1)
    tokens[:, 1] = tokens[:, 0]  # both agents see the very same sequence
    logits = logits_of(model, tokens)
    assert not torch.allclose(logits[:, 0], logits[:, 1])
    with torch.no_grad():  # give agent 1 agent 0's embedding table: then the agents are indistinguishable
        table = model.tok_emb.weight.view(2, -1, config.n_embd)
        table[1] = table[0]
    logits = logits_of(model, tokens)
    assert torch.equal(logits[:, 0], logits[:, 1])


# ---------------------------------------------------------------------------------------------- causality
@pytest.mark.parametrize("context", CONTEXTS)
def test_changing_a_later_token_leaves_earlier_logits_unchanged(context: str) -> None:
    config = tiny_config(3, context=context)
    model = tiny_model(config)
    tokens = random_tokens(config)
    base = logits_of(model, tokens)
    for p in (1, 5, config.context_len * config.transition_dim + 2, config.block_size - 2):
        if (p + 1) % config.transition_dim == 0:
            continue  # reward-to-go inputs are placeholders; they change nothing at all (tested below)
        changed = logits_of(model, bump(tokens, 1, [p], config.n_bins))
        assert torch.equal(changed[:, 1, :p], base[:, 1, :p]), f"position {p} leaked backwards"
        assert not torch.equal(changed[:, 1, p:], base[:, 1, p:]), f"position {p} changed nothing"


@pytest.mark.parametrize("context", CONTEXTS)
def test_reward_to_go_tokens_change_no_logits(context: str) -> None:
    config = tiny_config(3, context=context)
    model = tiny_model(config)
    tokens = random_tokens(config)
    base = logits_of(model, tokens)
    rtg = list(range(config.transition_dim - 1, config.block_size, config.transition_dim))
    for agent in range(3):
        for p in rtg:
            assert torch.equal(logits_of(model, bump(tokens, agent, [p], config.n_bins)), base)
    changed = tokens.clone()
    changed[:, :, rtg] = torch.randint(0, config.n_bins, changed[:, :, rtg].shape)
    assert torch.equal(logits_of(model, changed), base)


# ---------------------------------------------------------------------------------------------- routing
def dependence(model: COMAT, tokens: torch.Tensor, positions: range) -> np.ndarray:
    """(A, A) bool: entry [i, j] says agent i's logits moved when agent j's tokens at ``positions`` changed."""
    a = model.config.n_agents
    base = logits_of(model, tokens)
    out = np.zeros((a, a), bool)
    for j in range(a):
        changed = logits_of(model, bump(tokens, j, positions, model.config.n_bins))
        finite = torch.isfinite(base)
        diff = (changed - base).masked_fill(~finite, 0.0).abs().amax(dim=(0, 2, 3))  # (A,)
        out[:, j] = (diff > 0).numpy()
        moved = diff[diff > 0]
        assert (moved > 1e-6).all(), f"a dependence so weak ({moved.min():.2e}) it may be rounding"
    return out


def adjacency(neighbours: tuple[tuple[int, ...], ...]) -> np.ndarray:
    a = len(neighbours)
    m = np.zeros((a, a), bool)
    for i, nbrs in enumerate(neighbours):
        m[i, list(nbrs)] = True
    return m


ROUTING_CASES = [
    pytest.param(4, (), id="cyclic-4"),
    pytest.param(6, (), id="cyclic-6"),
    pytest.param(5, ((1, 2), (0,), (0, 3), (2,), ()), id="custom-5-with-loner"),
]


@pytest.mark.parametrize("context", ["attention", "mlp"])
@pytest.mark.parametrize(("n_agents", "neighbours"), ROUTING_CASES)
def test_agents_see_exactly_their_neighbours_history(
    n_agents: int, neighbours: tuple[tuple[int, ...], ...], context: str
) -> None:
    config = tiny_config(n_agents, context=context, neighbours=neighbours)
    model = tiny_model(config)
    tokens = random_tokens(config)
    got = dependence(model, tokens, history_positions(config))
    expected = adjacency(config.neighbours) | np.eye(n_agents, dtype=bool)
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize("context", CONTEXTS)
@pytest.mark.parametrize(("n_agents", "neighbours"), ROUTING_CASES)
def test_no_agent_sees_another_agents_future(
    n_agents: int, neighbours: tuple[tuple[int, ...], ...], context: str
) -> None:
    config = tiny_config(n_agents, context=context, neighbours=neighbours)
    model = tiny_model(config)
    got = dependence(model, random_tokens(config), future_positions(config))
    np.testing.assert_array_equal(got, np.eye(n_agents, dtype=bool))


def test_without_context_agents_never_see_each_other() -> None:
    config = tiny_config(4, context="none")
    model = tiny_model(config)
    got = dependence(model, random_tokens(config), range(config.block_size))
    np.testing.assert_array_equal(got, np.eye(4, dtype=bool))


@pytest.mark.parametrize("context", CONTEXTS)
@pytest.mark.parametrize("n_missing", [1, 2])
def test_padded_history_steps_do_not_influence_valid_outputs(context: str, n_missing: int) -> None:
    config = tiny_config(4, context=context)
    model = tiny_model(config)
    tokens = random_tokens(config)
    valid = all_valid(config)
    valid[:, :n_missing] = False
    with torch.no_grad():
        base, base_loss = model(tokens, valid)
    first_valid = n_missing * config.transition_dim
    changed = tokens.clone()
    changed[:, :, :first_valid] = torch.randint(0, config.n_bins, changed[:, :, :first_valid].shape)
    with torch.no_grad():
        logits, loss = model(changed, valid)
    assert torch.equal(logits[:, :, first_valid:], base[:, :, first_valid:])
    assert torch.equal(loss, base_loss)
    # and the same tokens marked valid do matter
    with torch.no_grad():
        unmasked, _ = model(changed, all_valid(config))
    assert not torch.equal(unmasked[:, :, first_valid:], base[:, :, first_valid:])


# ---------------------------------------------------------------------------------------------- planning pieces
@pytest.mark.parametrize("context", CONTEXTS)
@pytest.mark.parametrize("n_missing", [0, 1, 2])
@pytest.mark.parametrize("chunk", [1, 3])
def test_prefix_and_extend_match_the_full_trunk(context: str, n_missing: int, chunk: int) -> None:
    config = tiny_config(3, context=context, n_layer=2)
    model = tiny_model(config)
    b, a = 2, config.n_agents
    tokens = random_tokens(config, batch=b).reshape(b * a, -1)  # (N, L)
    agent = torch.arange(a).repeat(b)
    step_valid = torch.ones(b * a, config.window_steps, dtype=torch.bool)
    step_valid[:, :n_missing] = False
    t0 = config.context_len * config.transition_dim + 1  # the history and o_{t_s,1}
    with torch.no_grad():
        full = model.trunk(tokens, agent, model.token_valid(step_valid, config.block_size))
        emb, cache = model.prefix(tokens[:, :t0], agent, step_valid)
        pieces = [emb]
        for start in range(t0, config.block_size, chunk):
            pieces.append(model.extend(tokens[:, start : start + chunk], agent, cache))
    assert cache.length == config.block_size
    first_valid = n_missing * config.transition_dim
    torch.testing.assert_close(torch.cat(pieces, 1)[:, first_valid:], full[:, first_valid:], rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("context", CONTEXTS)
def test_pieces_compose_to_the_training_forward(context: str) -> None:
    config = tiny_config(4, context=context)
    model = tiny_model(config)
    b, a = 2, config.n_agents
    tokens = random_tokens(config, batch=b)
    valid = all_valid(config, b)
    valid[0, 0] = False
    flat_valid = valid[:, None].expand(b, a, -1).reshape(b * a, -1)
    agent = torch.arange(a).repeat(b)
    with torch.no_grad():
        expected = logits_of(model, tokens, valid)
        emb = model.trunk(tokens.reshape(b * a, -1), agent, model.token_valid(flat_valid, config.block_size))
        ctx = None
        if context != "none":
            msg, ok = model.send_context(emb, flat_valid)
            ctx = model.receive_context(msg.view(b, a, *msg.shape[1:]), ok.view(b, a, -1))
        start = config.context_len * config.transition_dim
        logits = model.decode(emb[:, start:], start, ctx).view(b, a, -1, config.vocab_size)
    torch.testing.assert_close(logits, expected[:, :, start:], rtol=1e-5, atol=1e-5)
    if context == "none":
        with pytest.raises(ValueError, match="sends no context"):
            model.send_context(emb, flat_valid)


def test_loss_mask_buffer_is_the_windows_mask() -> None:
    config = tiny_config(2)
    assert torch.equal(tiny_model(config).loss_mask, loss_mask(config))


# ---------------------------------------------------------------------------------------------- artifacts
def _artifact(tmp_path: Path, context: str = "attention") -> tuple[COMAT, Path]:
    config = tiny_config(3, context=context)
    model = tiny_model(config, seed=5)
    rng = np.random.default_rng(0)
    tok = Tokenizer.fit(rng.normal(size=(50, 3, config.transition_dim)), config.obs_dim, config.act_dim, config.n_bins)
    spec = EnvSpec(name="toy", n_agents=3, obs_dim=config.obs_dim, act_dim=config.act_dim)
    out = save_artifact(tmp_path / "art", model, tok, spec, dataset={"sha256": "ab" * 32},
                        train_config={"seed": 0}, metrics={"val_loss": 1.5})
    return model, out


@pytest.mark.parametrize("context", CONTEXTS)
def test_artifact_round_trip_gives_identical_logits(tmp_path: Path, context: str) -> None:
    model, path = _artifact(tmp_path, context)
    loaded = load_artifact(path)
    assert loaded.config == model.config
    assert not loaded.model.training
    tokens = random_tokens(model.config, batch=2, seed=3)
    assert torch.equal(logits_of(loaded.model, tokens), logits_of(model, tokens))
    manifest = read_manifest(path)
    assert manifest["metrics"] == {"val_loss": 1.5}
    assert manifest["dataset"]["sha256"] == "ab" * 32
    assert {"comat", "torch", "safetensors"} <= set(manifest["versions"])
    np.testing.assert_array_equal(loaded.tokenizer.edges, Tokenizer.from_dict(manifest["tokenizer"]).edges)
    again = load_model_from_bytes(manifest, (path / WEIGHTS_FILE).read_bytes())
    assert torch.equal(logits_of(again.model, tokens), logits_of(model, tokens))


def test_corrupt_weights_are_refused(tmp_path: Path) -> None:
    _, path = _artifact(tmp_path)
    data = bytearray((path / WEIGHTS_FILE).read_bytes())
    data[len(data) // 2] ^= 0xFF
    (path / WEIGHTS_FILE).write_bytes(bytes(data))
    with pytest.raises(ArtifactError, match="does not match the manifest"):
        load_artifact(path)


def test_manifest_with_a_wrong_weights_hash_is_refused(tmp_path: Path) -> None:
    _, path = _artifact(tmp_path)
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    manifest["weights_sha256"] = "0" * 64
    (path / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match="does not match the manifest"):
        load_artifact(path)


def test_unreadable_weights_matching_their_hash_are_refused(tmp_path: Path) -> None:
    import hashlib

    _, path = _artifact(tmp_path)
    junk = b"definitely not safetensors"
    manifest = read_manifest(path)
    manifest["weights_sha256"] = hashlib.sha256(junk).hexdigest()
    with pytest.raises(ArtifactError, match="not a readable safetensors file"):
        load_model_from_bytes(manifest, junk)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda m: m.pop("tokenizer"), r"missing key\(s\) \['tokenizer'\]"),
        (lambda m: m.update(format="comat.artifact/0"), "unknown format"),
        (lambda m: m["model_config"].update(n_embd=17), "invalid model_config"),
    ],
)
def test_bad_manifests_are_refused(tmp_path: Path, edit: object, message: str) -> None:
    _, path = _artifact(tmp_path)
    manifest = json.loads((path / MANIFEST_FILE).read_text())
    edit(manifest)  # type: ignore[operator]
    (path / MANIFEST_FILE).write_text(json.dumps(manifest))
    with pytest.raises(ArtifactError, match=message):
        load_artifact(path)


def test_weights_of_another_config_are_refused(tmp_path: Path) -> None:
    _, path = _artifact(tmp_path)
    manifest = read_manifest(path)
    manifest["model_config"]["n_layer"] = 2
    with pytest.raises(ArtifactError, match="do not fit"):
        load_model_from_bytes(manifest, (path / WEIGHTS_FILE).read_bytes())
    (path / WEIGHTS_FILE).unlink()
    with pytest.raises(ArtifactError, match=r"missing model\.safetensors"):
        load_artifact(path)


@pytest.mark.parametrize("context", ["attention", "mlp", "none"])
def test_training_forward_decodes_only_the_loss_span_with_the_same_loss(context: str) -> None:
    config = tiny_config(3, context=context, context_len=2, horizon=2)
    model = tiny_model(config)
    tokens = random_tokens(config, batch=3, seed=4)
    valid = all_valid(config, 3)
    valid[0, :2] = False  # an episode start
    weights = column_weights(config, action=3.0, reward=0.5, value=2.0)
    full, loss = model(tokens, valid, weights)
    span, fast = model(tokens, valid, weights, all_logits=False)
    start = model.loss_start - 1
    assert start > 0 and span.shape[2] == config.block_size - 1 - start
    torch.testing.assert_close(span, full[:, :, start:-1])
    torch.testing.assert_close(fast, loss)
    torch.testing.assert_close(loss, model.loss(full, tokens, weights))


@pytest.mark.parametrize("amx", [False, True])
def test_bf16_attention_runs_in_fp32_on_a_cpu_without_amx(monkeypatch: pytest.MonkeyPatch, amx: bool) -> None:
    """Under bf16 autocast the attention's own products run in fp32 unless the CPU has AMX (torch's bf16 flash
    attention is fast only there); everything around them stays bf16."""
    import torch.nn.functional as F

    from comat_core import hardware
    from comat_core.model.transformer import CausalSelfAttention

    flags = frozenset({"avx512f", "avx512_bf16"} | ({"amx_bf16"} if amx else set()))
    monkeypatch.setattr(hardware, "cpu_info", lambda: ("test cpu", flags))
    assert hardware.bf16_attention("cpu") is amx and hardware.bf16_attention("cuda")
    cfg = tiny_config(n_embd=32, n_head=2)
    torch.manual_seed(0)
    attn = CausalSelfAttention(cfg).eval()
    n, t, d = 3, 11, cfg.n_embd
    x = torch.randn(n, t, d)
    mask = torch.ones(t, t, dtype=torch.bool).tril()[None, None].expand(n, 1, t, t)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        y = attn(x, mask)
        q, k, v = attn._heads(x)
        assert y.dtype == q.dtype == torch.bfloat16
        expected = {}
        for dtype in (torch.bfloat16, torch.float32):
            with torch.autocast("cpu", enabled=False):
                r = F.scaled_dot_product_attention(q.to(dtype), k.to(dtype), v.to(dtype), attn_mask=mask)
            expected[dtype] = attn.proj(r.to(torch.bfloat16).transpose(1, 2).reshape(n, t, d))
    assert not torch.equal(expected[torch.bfloat16], expected[torch.float32])  # the two ways can be told apart
    assert torch.equal(y, expected[torch.bfloat16 if amx else torch.float32])
