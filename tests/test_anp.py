"""Tests for anp.py: MAR's set invariances, masking, latent path, memory caching, and a short GP run."""
import pytest
import torch

import anp

X_DIM, HIDDEN, LATENT = 12, 32, 16


def make_mar(stochastic=True, seed=0):
    torch.manual_seed(seed)
    return anp.MAR(X_DIM, hidden=HIDDEN, latent_dim=LATENT, n_heads=4, stochastic=stochastic)


def context(n, dof, seed=1):
    """n context pairs with dof real action dims, padded to 14 with garbage the mask must hide."""
    g = torch.Generator().manual_seed(seed)
    x_C = torch.randn(n, X_DIM, generator=g)
    y_C = torch.randn(n, anp.Y_WIDTH, generator=g)
    y_mask = torch.zeros(n, anp.Y_WIDTH, dtype=torch.bool)
    y_mask[:, :dof] = True
    y_C[~y_mask] = 1e3
    return x_C, y_C, y_mask


def queries(b=5, seed=2):
    return torch.randn(b, X_DIM, generator=torch.Generator().manual_seed(seed))


def test_mlp_keeps_the_sequential_keys_and_numbers():
    """MLP is the reference's batch_mlp as nn.Sequential(Linear, ReLU, Linear, ReLU, Linear): its keys, so that
    checkpoints load, and its outputs bit for bit, forward and backward."""
    torch.manual_seed(0)
    seq = torch.nn.Sequential(torch.nn.Linear(6, 8), torch.nn.ReLU(), torch.nn.Linear(8, 8), torch.nn.ReLU(),
                              torch.nn.Linear(8, 3))
    mlp = anp.MLP(6, 8, 3, 3)
    assert list(mlp.state_dict()) == list(seq.state_dict())
    mlp.load_state_dict(seq.state_dict())
    x = torch.randn(4, 5, 6, requires_grad=True)
    out_seq, out_mlp = seq(x), mlp(x)
    assert torch.equal(out_seq, out_mlp)
    g = torch.randn_like(out_seq)
    assert torch.equal(torch.autograd.grad(out_seq, x, g)[0], torch.autograd.grad(out_mlp, x, g)[0])


@pytest.mark.parametrize("stochastic", [False, True])
def test_mar_output_is_invariant_to_context_order(stochastic):
    mar = make_mar(stochastic).eval()
    x_C, y_C, y_mask = context(9, 7)
    perm = torch.randperm(9, generator=torch.Generator().manual_seed(3))
    m, _ = mar(queries(), mar.encode_context(x_C, y_C, y_mask))
    m_perm, _ = mar(queries(), mar.encode_context(x_C[perm], y_C[perm], y_mask[perm]))
    torch.testing.assert_close(m_perm, m, rtol=1e-5, atol=1e-5)


def test_padded_context_entries_and_padded_action_dims_have_no_effect():
    mar = make_mar().eval()
    x_C, y_C, y_mask = context(6, 7)
    m, _ = mar(queries(), mar.encode_context(x_C, y_C, y_mask))
    # Three padded set entries holding NaN and huge values, interleaved with the real ones.
    x_pad = torch.cat([x_C, torch.full((3, X_DIM), float("nan"))])[[0, 6, 1, 2, 7, 3, 4, 8, 5]]
    y_pad = torch.cat([y_C, torch.full((3, anp.Y_WIDTH), float("nan"))])[[0, 6, 1, 2, 7, 3, 4, 8, 5]]
    mask_pad = torch.cat([y_mask, torch.ones(3, anp.Y_WIDTH, dtype=torch.bool)])[[0, 6, 1, 2, 7, 3, 4, 8, 5]]
    set_mask = torch.tensor([1, 0, 1, 1, 0, 1, 1, 0, 1], dtype=torch.bool)
    m_pad, _ = mar(queries(), mar.encode_context(x_pad, y_pad, mask_pad, set_mask))
    torch.testing.assert_close(m_pad, m, rtol=1e-5, atol=1e-5)
    # Values in masked-out action dims are never read ...
    y_other = y_C.clone()
    y_other[~y_mask] = float("nan")
    torch.testing.assert_close(mar(queries(), mar.encode_context(x_C, y_other, y_mask))[0], m)
    # ... but the real ones are.
    y_real = y_C.clone()
    y_real[:, 0] += 1.0
    assert not torch.allclose(mar(queries(), mar.encode_context(x_C, y_real, y_mask))[0], m, atol=1e-4)


def test_7dof_and_14dof_pairs_share_one_memory():
    mar = make_mar().eval()
    x7, y7, mask7 = context(5, 7, seed=1)
    x14, y14, mask14 = context(4, 14, seed=4)
    mixed = mar.encode_context(torch.cat([x7, x14]), torch.cat([y7, y14]), torch.cat([mask7, mask14]))
    m_mixed, _ = mar(queries(), mixed)
    m_7, _ = mar(queries(), mar.encode_context(x7, y7, mask7))
    assert m_mixed.shape == (5, mar.out_dim) and torch.isfinite(m_mixed).all()
    assert not torch.allclose(m_mixed, m_7, atol=1e-4)


def test_kl_is_zero_when_posterior_and_prior_see_the_same_set():
    mar = make_mar().train()
    x_C, y_C, y_mask = context(8, 14)
    memory = mar.encode_context(x_C, y_C, y_mask)
    _, kl_same = mar(x_C, memory, y_C, y_mask)
    _, kl_other = mar(queries(8), memory, y_C, y_mask)
    assert abs(kl_same.item()) < 1e-6 and kl_other.item() > 1e-5
    model = anp.ANP(hidden=32, latent_dim=16, n_heads=4).train()
    x, y = torch.randn(2, 10, 1), torch.randn(2, 10, 1)
    _, kl = model(x, y, x, y)
    assert kl.shape == (2,) and kl.abs().max() < 1e-5


def test_sigma_floor_holds_even_when_the_network_pushes_sigma_to_zero():
    mar = make_mar()
    model = anp.ANP(hidden=32, latent_dim=16, n_heads=4)
    with torch.no_grad():  # the sigma halves of the output layers' biases to -inf
        list(mar.latent.head.children())[-1].bias[LATENT:] = -1e4
        list(model.decoder.children())[-1].bias[1:] = -1e4
    memory = mar.encode_context(*context(6, 7))
    x = torch.randn(3, 8, 1)
    p_y, _ = model.eval()(x, x, x)
    for sigma in (memory.prior_sigma, p_y.stddev):
        assert sigma.min() >= anp.SIGMA_FLOOR and torch.allclose(sigma, torch.full_like(sigma, anp.SIGMA_FLOOR))


@pytest.mark.parametrize("stochastic", [False, True])
def test_memory_encoded_once_equals_recomputation_per_query(stochastic):
    mar = make_mar(stochastic).eval()
    x_C, y_C, y_mask = context(7, 7)
    x_T = queries(4)
    m_batched, _ = mar(x_T, mar.encode_context(x_C, y_C, y_mask))
    for i in range(4):
        m_i, _ = mar(x_T[i : i + 1], mar.encode_context(x_C, y_C, y_mask))
        torch.testing.assert_close(m_i[0], m_batched[i], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("stochastic", [False, True])
def test_gradients_reach_every_mar_parameter(stochastic):
    mar = make_mar(stochastic).train()
    x_C, y_C, y_mask = context(6, 14)
    m, kl = mar(queries(), mar.encode_context(x_C, y_C, y_mask), y_C[:5], y_mask[:5])
    loss = (m * torch.randn_like(m)).sum() + (kl if stochastic else 0)
    loss.backward()
    missing = [n for n, p in mar.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing, f"no gradient for {missing}"


def test_deterministic_mar_has_no_latent_parameters_and_no_kl():
    mar = make_mar(stochastic=False).train()
    assert mar.latent is None and mar.out_dim == HIDDEN
    assert not [n for n, _ in mar.named_parameters() if n.startswith("latent")]
    assert sum(p.numel() for p in mar.parameters()) < sum(p.numel() for p in make_mar(True).parameters())
    x_C, y_C, y_mask = context(6, 7)
    m, kl = mar(queries(), mar.encode_context(x_C, y_C, y_mask), y_C[:5], y_mask[:5])
    assert m.shape == (5, HIDDEN) and kl is None


def test_eval_mode_uses_the_prior_mean_and_is_deterministic():
    mar = make_mar()
    x_C, y_C, y_mask = context(6, 7)
    memory = mar.encode_context(x_C, y_C, y_mask)
    mar.train()
    m1, _ = mar(queries(), memory, y_C[:5], y_mask[:5])
    m2, _ = mar(queries(), memory, y_C[:5], y_mask[:5])
    assert not torch.allclose(m1, m2)  # training samples z
    mar.eval()
    (e1, kl), (e2, _) = mar(queries(), memory, y_C[:5], y_mask[:5]), mar(queries(), memory)
    assert kl is None and torch.equal(e1, e2) and mar.out_dim == HIDDEN + LATENT
    torch.testing.assert_close(e1[:, HIDDEN:], memory.prior_mu.expand(5, -1))


def test_bad_input_is_rejected_with_a_message():
    mar = make_mar()
    x_C, y_C, y_mask = context(4, 7)
    with pytest.raises(ValueError, match="MAR expects x"):
        mar.encode_context(x_C[:, :5], y_C, y_mask)
    with pytest.raises(ValueError, match="y_mask must be bool"):
        mar.encode_context(x_C, y_C, y_mask.float())
    with pytest.raises(ValueError, match="MAR expects x_T"):
        mar(x_C[:, :5], mar.encode_context(x_C, y_C, y_mask))
    with pytest.raises(ValueError, match="at least one True"):
        mar.encode_context(x_C, y_C, y_mask, torch.zeros(4, dtype=torch.bool))
    with pytest.raises(ValueError, match="divisible"):
        anp.MAR(X_DIM, hidden=30, n_heads=4)
    with pytest.raises(SystemExit):
        anp.main(["--gp", "--no-such-flag"])


@pytest.mark.parametrize("flags,message", [
    (["--lr", "nan"], "--lr must be a positive number, got nan"),
    (["--lr", "inf"], "--lr must be a positive number, got inf"),
    (["--lr", "0"], "--lr must be a positive number, got 0.0"),
    (["--steps", "0"], "--steps must be at least 1, got 0"),
    (["--out", "figure"], "--out figure: expected a .png file or an existing directory (which gets anp_gp.png)"),
    (["--no-such-flag"], "unrecognized arguments: --no-such-flag"),
])
def test_bad_gp_flags_are_one_line_before_training(flags, message, capsys, monkeypatch):
    monkeypatch.setattr(anp, "train_gp", lambda *args: pytest.fail("trained before refusing the flags"))
    with pytest.raises(SystemExit) as e:
        anp.main(["--gp", *flags])
    lines = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(lines) == 1 and lines[0].startswith(f"anp.py: error: {message}"), lines


def test_gp_figure_goes_where_it_is_said_to(tmp_path, capsys, monkeypatch, one_thread):
    """--out: an existing directory gets anp_gp.png, a .png path is that file (its directory made); the printed
    path is the written file. A file where a directory should be is refused before training."""
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(SystemExit) as e:
        anp.main(["--gp", "--steps", "1", "--out", str(tmp_path / "a_file" / "fig.png")])
    assert e.value.code == 2 and f"{tmp_path / 'a_file'} is a file, not a directory" in capsys.readouterr().err
    png = tmp_path / "new" / "fig.png"
    for out, written in ((tmp_path, tmp_path / anp.FIGURE), (png, png)):
        anp.main(["--gp", "--steps", "1", "--out", str(out)])
        assert capsys.readouterr().out.strip().splitlines()[-1].endswith(f"figure: {written}")
        assert written.read_bytes().startswith(b"\x89PNG")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", anp.FIGURE, "new"]


@pytest.fixture
def one_thread():
    # Small matmuls: OpenMP threads spend more on keeping in step than they save, and more so on shared cores.
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("seed", [0])
def test_short_gp_run_anp_fits_its_context_better_than_np(seed, one_thread):
    torch.manual_seed(seed)
    models = {"np": anp.NP(hidden=64, latent_dim=64, n_heads=4), "anp": anp.ANP(hidden=64, latent_dim=64, n_heads=4)}
    eval_gen = torch.Generator().manual_seed(100 + seed)
    held_out = [anp.gp_batch(eval_gen) for _ in range(4)]
    before = {k: anp.evaluate_gp(m, held_out)["context_nll"] for k, m in models.items()}
    for name, model in models.items():
        anp.train_gp(model, 250, 1e-3, torch.Generator().manual_seed(seed), name)
    after = {k: anp.evaluate_gp(m, held_out)["context_nll"] for k, m in models.items()}
    assert after["anp"] < before["anp"] and after["anp"] < after["np"] - 0.2, (before, after)


@pytest.mark.parametrize("stochastic,attentive", [(False, True), (True, True), (False, False)])
def test_per_position_sets_are_each_an_anp_of_their_own(stochastic, attentive):
    """PerPositionMAR, MetaVLA's per-position reading: S sets share the pairs' actions, and query j reading set j
    of a memory of S sets gives what MAR, the same weights, gives with a memory of set j alone; the stochastic KL
    is the sum of the sets' KLs. Read one position at a time (at_position, as predict_action decodes), set j
    gives the batched reading's m at j. The NP (attentive=False) too, in both readings."""
    torch.manual_seed(0)
    kwargs = dict(hidden=HIDDEN, latent_dim=LATENT, n_heads=4, stochastic=stochastic, attentive=attentive)
    mar = anp.MAR(X_DIM, **kwargs).train()
    per = anp.PerPositionMAR(X_DIM, **kwargs).train()
    per.load_state_dict(mar.state_dict())
    g = torch.Generator().manual_seed(5)
    _, y_C, y_mask = context(6, 7)
    x_C = torch.randn(3, 6, X_DIM, generator=g)  # (S, Nc, x_dim)
    x_T = torch.randn(4, 3, X_DIM, generator=g)  # (B, S, x_dim)
    y_T, y_T_mask = y_C[:4], y_mask[:4]
    torch.manual_seed(0)
    m, kl = per(x_T, per.encode_context(x_C, y_C, y_mask), y_T, y_T_mask)
    assert m.shape == (4, 3, per.out_dim)
    kls = []
    for j in range(3):
        torch.manual_seed(0)  # the same noise for z (one draw of (S, dz) against S draws of (1, dz): compare r_T)
        m_j, kl_j = mar(x_T[:, j], mar.encode_context(x_C[j], y_C, y_mask), y_T, y_T_mask)
        torch.testing.assert_close(m[:, j, :HIDDEN], m_j[:, :HIDDEN], rtol=1e-5, atol=1e-6)
        kls.append(kl_j)
    if stochastic:
        torch.testing.assert_close(kl, sum(kls), rtol=1e-5, atol=1e-6)
    per.eval()
    memory = per.encode_context(x_C, y_C, y_mask)
    for j in range(3):
        torch.testing.assert_close(per.at_position(x_T[:, j], memory, j), per(x_T, memory)[0][:, j], rtol=1e-5,
                                   atol=1e-6)
    with pytest.raises(ValueError, match="PerPositionMAR expects x_T"):
        per(x_T[:, 0], memory)
    with pytest.raises(ValueError, match="a memory of one context set"):
        mar(x_T[:, 0], memory)


def test_attention_weights_are_the_softmax_that_weighs_the_values():
    """AttentionBlock.weights writes out the softmax that scaled_dot_product_attention applies: weights @ v is the
    attention's output, each row sums to 1 and a masked pair gets none; MAR.attention averages them over heads."""
    mar = make_mar(False).eval()
    x_C, y_C, y_mask = context(7, 7)
    set_mask = torch.tensor([True] * 5 + [False] * 2)
    memory = mar.encode_context(x_C, y_C, y_mask, set_mask)
    block = mar.deterministic.cross_attn
    query = mar.deterministic.key_query_mlp(queries(4)[None])  # (1, 4, C)
    w = block.weights(query, memory.k, memory.set_mask)  # (1, nh, 4, Nc)
    q = block._heads(block.q_proj(query))
    want = torch.nn.functional.scaled_dot_product_attention(q, memory.k, memory.v,
                                                            attn_mask=memory.set_mask[:, None, None])
    torch.testing.assert_close(w @ memory.v, want, rtol=1e-5, atol=1e-6)
    a = mar.attention(queries(4), memory)  # (B, Nc)
    assert a.shape == (4, 7) and torch.all(a[:, 5:] == 0)
    torch.testing.assert_close(a.sum(1), torch.ones(4))
    assert (a[:, :5] - 0.2).abs().max() > 1e-4  # not uniform over the 5 real pairs, even at initialisation


def test_the_np_gives_every_target_of_a_set_the_same_m():
    """attentive=False: r_T = mean_i r_Ci, whatever x_T; so W_m m adds one vector to every target of a set, and
    cannot flip a function of x_T as the sign above does (the ANP's cross-attention output depends on x_T)."""
    torch.manual_seed(0)
    np_mar = anp.MAR(X_DIM, hidden=HIDDEN, n_heads=4, attentive=False)
    memory = np_mar.encode_context(*context(9, 7))
    m, kl = np_mar(queries(), memory)
    assert m.shape == (5, HIDDEN) and kl is None and memory.k is None
    assert torch.equal(m, m[:1].expand_as(m)) and m.abs().sum() > 0
    x_C, y_C, y_mask = context(9, 7)
    r_C = np_mar.deterministic.pair_mlp(np_mar._pairs(x_C[None], y_C, y_mask))[0]  # (Nc, C): the NP's mean of these
    torch.testing.assert_close(m[0], r_C.mean(0))
    with pytest.raises(ValueError, match="no attention"):
        np_mar.attention(queries(), memory)
