"""metavla.py against the reference implementations (transformers' Llama, timm's ViTs, OpenVLA's
tokenizer arithmetic) on tiny random weights, plus the invariances and checkpoint round trips."""
import copy
import json
import os
import re
import shutil

import numpy as np
import pytest
import timm
import torch
import transformers

import loading
import metavla as mv
import openvla_hf
import toy_curriculum


# ---------------------------------------------------------------------------------------------------
# Llama against transformers


@pytest.fixture(scope="module")
def hf_llama_dir(tmp_path_factory):
    torch.manual_seed(0)
    config = transformers.LlamaConfig(vocab_size=160, hidden_size=64, intermediate_size=96, num_hidden_layers=3,
                                      num_attention_heads=4, num_key_value_heads=2, rms_norm_eps=1e-5,
                                      rope_theta=500.0, tie_word_embeddings=False)
    ref = transformers.LlamaForCausalLM(config).eval()
    path = tmp_path_factory.mktemp("hf_llama")
    ref.save_pretrained(path, max_shard_size="60KB")  # several shards + model.safetensors.index.json
    return path, ref


def test_llama_logits_match_transformers(hf_llama_dir):
    path, ref = hf_llama_dir
    assert (path / loading.INDEX_FILE).exists() and len(loading.checkpoint_files(path)) > 1
    ours = mv.Llama.from_pretrained(path).eval()
    assert ours.config.kv_heads == 2 and ours.config.heads == 4
    ids = torch.randint(0, 160, (2, 19))
    with torch.no_grad():
        torch.testing.assert_close(ours(ids), ref(ids).logits, atol=1e-4, rtol=0)


def test_llama_padding_sees_the_same_positions(hf_llama_dir):
    """A right-padded row gives the logits it gives alone (positions count real tokens only)."""
    ours = mv.Llama.from_pretrained(hf_llama_dir[0]).eval()
    ids = torch.randint(3, 160, (2, 12))
    mask = torch.ones_like(ids)
    mask[1, 7:] = 0
    with torch.no_grad():
        both = ours(ids, attention_mask=mask)
        alone = ours(ids[1:, :7])
    torch.testing.assert_close(both[1, :7], alone[0], atol=1e-5, rtol=0)


def test_under_cpu_bf16_autocast_the_llama_attends_in_fp32_and_stays_near_fp32(hf_llama_dir, monkeypatch):
    """train.py --cpu-bf16: under CPU bf16 autocast the projections run in bf16 and the attention in fp32 (torch's
    bf16 attention backward is slow on the CPU); logits and gradients stay within bf16's rounding of fp32's, with
    a padding mask (row 1) and with the causal mask alone (row 0 by itself)."""
    ours = mv.Llama.from_pretrained(hf_llama_dir[0])
    ids = torch.randint(3, 160, (2, 12))
    mask = torch.ones_like(ids)
    mask[1, 7:] = 0
    dtypes = []
    attend = torch.nn.functional.scaled_dot_product_attention

    def spy(q, k, v, **how):
        dtypes.append((q.dtype, k.dtype, v.dtype, torch.is_autocast_enabled("cpu")))
        return attend(q, k, v, **how)
    monkeypatch.setattr(torch.nn.functional, "scaled_dot_product_attention", spy)
    for batch, attention_mask in ((ids, mask), (ids[:1], None)):
        results = []
        for bf16 in (False, True):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                logits = ours(batch, attention_mask=attention_mask)
            logits.float().logsumexp(-1).sum().backward()
            results.append((logits.float(), {n: p.grad.clone() for n, p in ours.named_parameters()}))
            ours.zero_grad(set_to_none=True)
        (fp32, fp32_grads), (bf16, bf16_grads) = results
        assert not torch.equal(bf16, fp32)  # the products did run in bf16
        assert (bf16 - fp32).abs().max() < 0.02 * fp32.abs().max()
        for n, g in fp32_grads.items():
            assert (bf16_grads[n] - g).norm() < 0.05 * g.norm(), n
    layers = ours.config.layers
    assert len(dtypes) == 4 * layers and all(d[:3] == (torch.float32,) * 3 and not d[3] for d in dtypes)


def test_kv_cache_greedy_equals_recomputation(hf_llama_dir):
    ours = mv.Llama.from_pretrained(hf_llama_dir[0]).eval()
    prompt = torch.randint(0, 160, (2, 9))
    with torch.no_grad():
        seq, full_logits = prompt, []
        for _ in range(7):  # recompute the whole sequence every step
            logits = ours(seq)[:, -1]
            full_logits.append(logits)
            seq = torch.cat([seq, logits.argmax(-1, keepdim=True)], dim=1)
        cache = mv.KVCache()
        logits, cached, cached_logits = ours(prompt, cache=cache)[:, -1], [], []
        for _ in range(7):
            cached_logits.append(logits)
            nxt = logits.argmax(-1, keepdim=True)
            cached.append(nxt)
            logits = ours(nxt, cache=cache)[:, -1]
    assert torch.equal(torch.cat(cached, 1), seq[:, 9:])
    torch.testing.assert_close(torch.stack(cached_logits), torch.stack(full_logits), atol=1e-5, rtol=0)


def test_llama_loader_names_bad_keys(hf_llama_dir, tmp_path):
    from safetensors.torch import load_file, save_file

    path, _ = hf_llama_dir
    state = {}
    for f in loading.checkpoint_files(path):
        state.update(load_file(f))
    (tmp_path / "config.json").write_text((path / "config.json").read_text())
    cases = {
        "unexpected key 'model.layers.1.mlp.up_proj.wieght'":
            lambda s: s.update({"model.layers.1.mlp.up_proj.wieght": s.pop("model.layers.1.mlp.up_proj.weight")}),
        "missing key 'model.layers.2.self_attn.k_proj.weight'":
            lambda s: s.pop("model.layers.2.self_attn.k_proj.weight"),
        "key 'model.norm.weight' has shape (65,)": lambda s: s.update({"model.norm.weight": torch.ones(65)}),
    }
    for name, corrupt in cases.items():
        s = dict(state)
        corrupt(s)
        save_file(s, tmp_path / "model.safetensors")
        with pytest.raises(loading.CheckpointError, match=re.escape(name)):
            mv.Llama.from_pretrained(tmp_path)


# ---------------------------------------------------------------------------------------------------
# ViTs against timm


def _timm_pair(kind):
    from timm.models.vision_transformer import VisionTransformer

    torch.manual_seed(1)
    if kind == "dinov2_reg4":  # vit_large_patch14_reg4_dinov2 in miniature
        timm_kw = dict(img_size=28, patch_size=7, embed_dim=64, depth=4, num_heads=4, mlp_ratio=4, init_values=1e-5,
                       reg_tokens=4, no_embed_class=True, num_classes=0)
        ours = mv.ViTConfig(image_size=28, patch_size=7, dim=64, depth=4, heads=4, mlp_dim=256, class_token=True,
                            registers=4, layer_scale=True)
    else:  # vit_so400m_patch14_siglip_224 in miniature
        timm_kw = dict(img_size=28, patch_size=7, embed_dim=72, depth=4, num_heads=4, mlp_ratio=3.7362,
                       class_token=False, global_pool="map", num_classes=0)
        ours = mv.ViTConfig(image_size=28, patch_size=7, dim=72, depth=4, heads=4, mlp_dim=int(72 * 3.7362),
                            class_token=False)
    ref = VisionTransformer(**timm_kw).eval()
    with torch.no_grad():  # LayerScale at 1e-5 would hide errors in the residual branches
        for name, p in ref.named_parameters():
            if name.endswith("gamma") or "token" in name:
                p.normal_()
    return ref, ours


@pytest.mark.parametrize("kind", ["dinov2_reg4", "siglip"])
def test_vit_features_match_timm(kind, tmp_path):
    ref, config = _timm_pair(kind)
    loading.save_tensors(ref.state_dict(), tmp_path / "model.safetensors")
    table = openvla_hf.vit_key_table("", "", config, layer_scale="gamma")
    ours = loading.load_into(lambda: mv.ViT(config), [tmp_path / "model.safetensors"], table, torch.float32,
                             "cpu").eval()
    assert len(ours.blocks) == 3  # block 3 (the last) is skipped by name: features come from block 2
    x = torch.randn(2, 3, 28, 28)
    with torch.no_grad():
        (want,) = ref.get_intermediate_layers(x, n={2})  # OpenVLA: n = {depth - 2}, no norm, no prefix tokens
        torch.testing.assert_close(ours(x), want, atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------------------
# ActionTokenizer against OpenVLA's arithmetic (prismatic/vla/action_tokenizer.py, written out here)


def openvla_encode(action, vocab=32000, n_bins=256):
    bins = np.linspace(-1, 1, n_bins)
    return vocab - np.digitize(np.clip(action, -1.0, 1.0), bins)


def openvla_decode(ids, vocab=32000, n_bins=256):
    bins = np.linspace(-1, 1, n_bins)
    centers = (bins[:-1] + bins[1:]) / 2.0
    return centers[np.clip(vocab - ids - 1, a_min=0, a_max=centers.shape[0] - 1)]


def test_action_tokenizer_matches_openvla():
    tok = mv.ActionTokenizer(32000)
    rng = np.random.default_rng(0)
    a = np.concatenate([rng.uniform(-1.3, 1.3, 100_000), np.linspace(-1, 1, 256), [-1.0, 1.0, -5.0, 5.0, 0.0]])
    assert np.array_equal(tok.encode(a), openvla_encode(a))
    ids = np.arange(32000 - 300, 32000)  # the top 300 ids, action ids and the text ids below them
    assert np.array_equal(tok.decode(ids), openvla_decode(ids))
    b = a[:100_000].reshape(4, -1, 5)
    assert np.array_equal(tok.encode(b), openvla_encode(b))  # any leading shape


def test_action_tokenizer_known_values():
    tok = mv.ActionTokenizer(32000)
    assert tok.encode(np.array([-1.0, 1.0])).tolist() == [31999, 31744]
    np.testing.assert_allclose(tok.decode(np.array([31744, 31745, 31999, 31872])), [0.99608, 0.99608, -0.99608, 0.0],
                               atol=1e-5)
    assert len(np.unique(tok.decode(np.arange(31744, 32000)))) == 255
    a = np.random.default_rng(1).uniform(-1, 1, 10_000)
    assert np.abs(tok.decode(tok.encode(a)) - a).max() <= 2 / 255 + 1e-9  # within one bin width


# ---------------------------------------------------------------------------------------------------
# MetaVLA tiny


@pytest.fixture()
def tiny():
    torch.manual_seed(0)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny()).eval()
    stats = {"q01": [-1.0] * 6 + [0.0], "q99": [1.0] * 6 + [1.0], "mask": [True] * 6 + [False]}
    model.dataset_statistics = {"toy": {"action": {**stats, "mean": [0.0] * 7, "std": [1.0] * 7,
                                                   "min": stats["q01"], "max": stats["q99"]}}}
    return model


def test_labels_cover_exactly_the_action_tokens_and_eos(tiny):
    actions = np.array([[0.1, -0.2, 0.3, 0.0, 0.5, -1.0, 1.0], [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.0]])
    ids, mask, labels = tiny.tokenize(["put the bowl on the plate", "open the drawer"], actions)
    for i in range(2):
        n = int(mask[i].sum())
        want = tiny.action_tokenizer.encode(actions[i]).tolist() + [tiny.config.eos_id]
        assert labels[i, n - 8:n].tolist() == want and ids[i, n - 8:n].tolist() == want
        assert (labels[i, :n - 8] == mv.IGNORE_INDEX).all() and (labels[i, n:] == mv.IGNORE_INDEX).all()
    prompt = mv.prompt_ids(tiny.tokenizer, "Open the drawer")
    assert tiny.tokenizer.decode(prompt) == "In: What action should the robot take to open the drawer?\nOut: "
    out = tiny(torch.randn(2, 3, 64, 64), ids, mask, labels)
    assert out.logits.shape == (2, 1 + tiny.config.n_patches + ids.shape[1] - 1, tiny.config.llm.vocab_size)
    assert torch.isfinite(out.loss) and out.loss.item() > 0


def test_metrics_on_a_hand_built_example():
    tok = mv.ActionTokenizer(515)
    V = 576
    a_ids = [500, 400, 300]  # three action tokens, then EOS (2)
    labels = torch.tensor([[mv.IGNORE_INDEX, mv.IGNORE_INDEX] + a_ids + [2]])
    # Predictions at positions 1..4 (each predicts the next token): 500 right, 401 (one bin off), 300 right, EOS wrong.
    pred = [7, 500, 401, 300, 9, 0]
    logits = torch.full((1, 6, V), -10.0)
    for t, p in enumerate(pred):
        logits[0, t, p] = 10.0
    ce, acc, l1, plan_ce = mv.imitation_metrics(logits, labels, tok)
    assert acc.item() == pytest.approx(2 / 3)  # EOS is not an action token
    assert l1.item() == pytest.approx((2 / 255) / 3, abs=1e-6)
    logp = torch.log_softmax(logits[0, 1:5], -1)
    want = -(logp[0, 500] + logp[1, 400] + logp[2, 300] + logp[3, 2]) / 4
    assert ce.item() == pytest.approx(want.item(), rel=1e-5)


def test_plan_tokens_come_first_and_are_scored_apart(tiny):
    """config.plan_tokens: the labels are [plan, action, EOS], the plan's tokens as given (here an action bin and a
    text token); the plan's CE is its own term, and the imitation loss, accuracy and L1 are the action's alone, as
    without a plan; MAR's y_T holds the action only."""
    torch.manual_seed(0)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(plan_tokens=2, mar=True)).eval()
    at = model.action_tokenizer
    actions = np.array([[0.1, -0.2, 0.3, 0.0, 0.5, -1.0, 1.0]])
    plans = np.array([[at.encode(np.array([-0.5]))[0], model.tokenizer.encode("r")[0]]])  # (1, 2) token ids
    with pytest.raises(ValueError, match=r"plan_tokens 2.*\(1, 2\)"):
        model.tokenize(["open the drawer"], actions)
    ids, mask, labels = model.tokenize(["open the drawer"], actions, plans=plans)
    n = int(mask[0].sum())
    tail = plans[0].tolist() + at.encode(actions[0]).tolist() + [model.config.eos_id]
    assert labels[0, n - 10:n].tolist() == tail and (labels[0, :n - 10] == mv.IGNORE_INDEX).all()
    with torch.no_grad():
        model.mar_head.weight.normal_()  # MAR's output reaches the logits
        model.set_context(torch.randn(5, 128), torch.rand(5, 14), torch.ones(5, 14, dtype=torch.bool))
        out = model(torch.randn(1, 3, 64, 64), ids, mask, labels)
    full = model.expand_mask(labels, mv.IGNORE_INDEX)[0, 1:]
    where = torch.nonzero(full != mv.IGNORE_INDEX)[:, 0]  # (10,) logits[0, j] predicts full[j]: plan, action, EOS
    nll = -torch.log_softmax(out.logits[0, where], -1)[torch.arange(10), full[where]]
    assert out.plan_ce.item() == pytest.approx(nll[:2].mean().item(), rel=1e-5)
    assert out.ce.item() == pytest.approx(nll[2:].mean().item(), rel=1e-5)
    assert out.loss.item() == pytest.approx(out.ce.item() + out.plan_ce.item(), rel=1e-5)
    hits = out.logits[0, where[2:9]].argmax(-1) == full[where[2:9]]
    assert out.action_accuracy.item() == pytest.approx(hits.float().mean().item())
    y, y_mask = mv.label_actions(model.expand_mask(labels, mv.IGNORE_INDEX), model)
    assert y_mask[0].tolist() == [True] * 7 + [False] * 7
    np.testing.assert_allclose(y[0, :7].numpy(), at.decode(at.encode(actions[0])), atol=1e-6)


@pytest.mark.parametrize("reading", mv.MAR_READINGS)
def test_training_logits_at_labelled_positions_only_give_the_same_loss_and_gradients(reading):
    """forward(all_logits=False), train.py's step: the LM head runs at the labelled positions only. Two prompts of
    different lengths (right padding moves the labels), a plan and MAR's bias (either reading): the loss, every
    metric and every gradient match the full-logits forward."""
    torch.manual_seed(0)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(plan_tokens=2, mar=True, mar_reading=reading)).train()
    with torch.no_grad():
        model.mar_head.weight.normal_()
    x_C = torch.randn(5, 128) if reading == "once" else torch.randn(5, model.config.mar_sets, 128)
    model.set_context(x_C, torch.rand(5, 14), torch.ones(5, 14, dtype=torch.bool))
    actions = np.random.default_rng(0).uniform(-1, 1, (2, 7))
    plans = np.array([[300, 400], [350, 17]])
    ids, mask, labels = model.tokenize(["open the drawer", "put the black bowl on the plate"], actions, plans=plans)
    assert mask[0].sum() < mask[1].sum()
    px = torch.randn(2, 3, 64, 64)
    outs, grads = [], []
    for all_logits in (True, False):
        out = model(px, ids, mask, labels, all_logits=all_logits)
        out.loss.backward()
        outs.append(out)
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
        model.zero_grad(set_to_none=True)
    full, part = outs
    assert part.logits is None and full.logits is not None
    for name in ("loss", "ce", "plan_ce", "action_accuracy", "l1_loss", "kl"):
        if getattr(full, name) is not None:
            torch.testing.assert_close(getattr(part, name), getattr(full, name), rtol=1e-5, atol=1e-6)
    assert grads[0].keys() == grads[1].keys() and "llm.lm_head.weight" in grads[0] and "mar_head.weight" in grads[0]
    for n in grads[0]:
        torch.testing.assert_close(grads[1][n], grads[0][n], rtol=1e-4, atol=1e-6, msg=n)


def test_the_kl_is_weighted_per_action_label_as_the_nll():
    """Eq. (2) bounds the batch's summed log-likelihood of its actions with one KL for the batch. The NLL is a mean
    per action label, so the loss adds the KL divided by the batch's action labels (3 samples x (7 actions and
    EOS) = 24): not by the 3 samples (8x as much), nor by all 30 labels with the 2 plan tokens, whose CE is the toy
    curriculum's own term beside eq. (2)."""
    torch.manual_seed(0)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(plan_tokens=2, mar=True, mar_stochastic=True)).train()
    model.set_context(torch.randn(6, 128), torch.rand(6, 14) * 2 - 1, torch.ones(6, 14, dtype=torch.bool))
    actions = np.random.default_rng(1).uniform(-1, 1, (3, 7))
    plans = np.array([[300, 400], [350, 17], [5, 6]])
    ids, mask, labels = model.tokenize(["open the drawer", "put the bowl on the plate", "turn on the stove"],
                                       actions, plans=plans)
    out = model(torch.randn(3, 3, 64, 64), ids, mask, labels, all_logits=False)
    assert (labels != mv.IGNORE_INDEX).sum() == 3 * (7 + 1 + 2)
    assert out.kl.item() > 1e-4  # the posterior sees the batch's actions, the prior the context's
    torch.testing.assert_close(out.loss, out.ce + out.kl / 24 + out.plan_ce)


def mar_model(seed=0):
    """A tiny MetaVLA whose MAR speaks: W_m random (it starts at zero), a context memory of 8 pairs."""
    torch.manual_seed(seed)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(mar=True)).eval()
    with torch.no_grad():
        model.mar_head.weight.normal_(0, 0.5)
    actions = torch.rand(8, 14) * 2 - 1
    model.set_context(torch.randn(8, 128), actions, torch.ones(8, 14, dtype=torch.bool))
    return model


def per_position_model(seed=0, scale=0.5):
    """mar_model with MAR reading at each of the 2 + 7 decoded positions (plan, then action tokens)."""
    torch.manual_seed(seed)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(mar=True, mar_reading="per-position", plan_tokens=2)).eval()
    toy_curriculum.ordinal_action_rows(model)  # the greedy decoder then picks action bins, which differ by input
    with torch.no_grad():
        model.mar_head.weight.normal_(0, scale)
    J = model.config.mar_sets
    model.set_context(torch.randn(8, J, 128), torch.rand(8, 14) * 2 - 1, torch.ones(8, 14, dtype=torch.bool))
    return model


def test_per_position_reading_adds_each_positions_own_w_m_m_at_the_decoded_positions_only():
    """The per-position reading: the logits at decoded position j move by W_m MAR(h_j; set j), the prompt's and
    EOS's positions are the backbone's own, and the sets differ (so the positions get different vectors)."""
    model = per_position_model()
    assert model.config.mar_sets == 9
    actions = np.random.default_rng(0).uniform(-1, 1, (2, 7))
    ids, mask, labels = model.tokenize(["open the drawer", "put the black bowl on the plate"], actions,
                                       plans=np.array([[300, 400], [350, 17]]))
    px = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        out = model(px, ids, mask, labels)
        full_labels = model.expand_mask(labels, mv.IGNORE_INDEX)
        h = model.llm.hidden(model.embed(px, ids), model.expand_mask(mask, 1))
        memory = model.context_memory()
        plain = mv.without_mar(copy.deepcopy(model))(px, ids, mask, labels).logits
    query = (full_labels != mv.IGNORE_INDEX).long().argmax(1) - 1
    for b in range(2):
        moved = (out.logits[b] - plain[b]).abs().amax(-1) > 0  # (T',)
        assert moved.nonzero()[:, 0].tolist() == list(range(int(query[b]), int(query[b]) + 9))  # not EOS's
        for j in (0, 4, 8):
            t = int(query[b]) + j
            want = model.mar_head(model.mar.at_position(h[b, t][None], memory, j))[0]
            torch.testing.assert_close(out.logits[b, t] - plain[b, t], want, rtol=1e-4, atol=1e-5)


def test_per_position_decoding_is_the_forward_pass_on_its_own_tokens(tiny):
    """predict_action with the per-position reading reads set j at decoded position j, through the KV cache: each
    token it picks is the argmax of the training forward pass (all positions at once) at that position, given the
    tokens it picked before."""
    model = per_position_model(seed=1, scale=0.03)  # W_m m small enough that the chosen bins vary
    model.dataset_statistics = tiny.dataset_statistics  # q01 -1, q99 1: the actions come back as bin centres
    images = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    instructions = ["put the bowl on the plate", "open the top drawer of the cabinet"]
    action, plan = model.predict_action(images, instructions, return_plan=True)
    ids, mask, labels = model.tokenize(instructions, action, plans=plan)  # [prompt, plan, action, EOS]
    with torch.no_grad():
        logits = model(model.preprocess(images), ids, mask, labels).logits
    full_labels = model.expand_mask(labels, mv.IGNORE_INDEX)
    for b in range(2):
        query = int((full_labels[b] != mv.IGNORE_INDEX).long().argmax()) - 1
        chosen = full_labels[b, query + 1:query + 10]  # the 9 tokens the decoder picked
        assert len(set(chosen.tolist())) > 3  # bins that differ, so a position read from the wrong set would show
        assert torch.equal(logits[b, query:query + 9].argmax(-1), chosen)


def test_set_context_refuses_features_of_the_other_reading():
    model = per_position_model()
    with pytest.raises(ValueError, match=r"x_C of shape \(8, 128\), expected \(Nc, 9, 128\) for MAR's per-position"):
        model.set_context(torch.randn(8, 128), torch.rand(8, 14), torch.ones(8, 14, dtype=torch.bool))


def test_without_mar_gives_exactly_the_logits_of_the_same_weights_without_mar():
    """--mar off: the backbone's logits alone, W h: those of an SFT model holding the same weights."""
    model = mar_model()
    ids, mask, _ = model.tokenize(["open the drawer", "put the bowl on the plate"])
    px = torch.randn(2, 3, 64, 64)
    with torch.no_grad():
        with_mar = model(px, ids, mask).logits
        sft = mv.MetaVLA(mv.MetaVLAConfig.tiny()).eval()
        sft.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("mar")})
        plain = sft(px, ids, mask).logits
        off = mv.without_mar(model)(px, ids, mask).logits
    assert torch.equal(off, plain) and not torch.allclose(with_mar, plain)
    assert model.mar is None and model.context is None and not model.config.mar


def test_a_shuffled_context_moves_the_logits_and_keeps_the_pairs_observations():
    """--context shuffled: each x_C keeps its place, the actions (and their masks) move to other pairs, by a
    seeded permutation; MAR's output, and so the logits, change."""
    model = mar_model()
    x_C, y_C, _ = model.context
    ids, mask, _ = model.tokenize(["open the drawer"])
    px = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        before = model(px, ids, mask).logits
        mv.shuffle_context(model, seed=7)
        after = model(px, ids, mask).logits
    x_S, y_S, _ = model.context
    assert torch.equal(x_S, x_C) and not torch.equal(y_S, y_C)
    assert sorted(map(tuple, y_S.tolist())) == sorted(map(tuple, y_C.tolist()))  # the same actions, moved
    assert (after - before).abs().max() > 1e-3
    again = mv.shuffle_context(mar_model(), seed=7).context[1]
    assert torch.equal(again, y_S)


def test_predict_action_decodes_the_plan_first(tiny):
    """With plan tokens the greedy decoder names the plan (its token ids come back), then the action follows from
    it: the first action token is the argmax after prompt + plan."""
    torch.manual_seed(1)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(plan_tokens=2)).eval()
    model.dataset_statistics = tiny.dataset_statistics  # q01 -1, q99 1: dx comes back as it is
    image = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    action, plan = model.predict_action(image, "put the bowl on the plate", return_plan=True)
    assert action.shape == (7,) and plan.shape == (2,)
    at = model.action_tokenizer
    ids, mask, _ = model.tokenize(["put the bowl on the plate"])
    ids = torch.cat([ids, torch.as_tensor(plan)[None]], dim=1)
    with torch.no_grad():
        logits = model(model.preprocess(image[None]), ids, torch.ones_like(ids)).logits
    assert action[0] == pytest.approx(float(at.decode(logits[0, -1].argmax()[None])[0]))
    assert np.array_equal(model.predict_action(image, "put the bowl on the plate"), action)


def test_ordinal_action_rows_score_nearby_bins_higher():
    """toy_curriculum.ordinal_action_rows: a hidden state along one bin's row scores the bins by their distance from
    it, in both tables, and leaves the text rows alone."""
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny())
    before = model.llm.lm_head.weight.detach().clone()
    toy_curriculum.ordinal_action_rows(model)
    at, ids = model.action_tokenizer, torch.arange(model.action_tokenizer.begin_id + 1, model.config.base_vocab)
    centres = torch.as_tensor(at.decode(ids.numpy()))
    for table in (model.llm.lm_head.weight, model.llm.embed_tokens.weight):
        rows = table.detach()[ids]
        for b in (3, 100, 200):
            scores = rows @ rows[b]
            distance = (centres - centres[b]).abs()
            near, far = scores[distance < 0.05], scores[distance > 0.3]
            assert scores.argmax() == b or torch.isclose(scores.max(), scores[b])
            assert near.min() > far.max()
    assert torch.equal(model.llm.lm_head.weight.detach()[:ids[0]], before[:ids[0]])


def test_mar_hook_is_zero_at_initialisation(tiny):
    config = mv.MetaVLAConfig.tiny(mar=True)
    torch.manual_seed(0)
    model = mv.MetaVLA(config).eval()
    ids, mask, labels = model.tokenize(["pick up the cube"] * 2, np.zeros((2, 7)))
    px = torch.randn(2, 3, 64, 64)
    base = model(px, ids, mask, labels, mar_vector=torch.zeros(2, model.mar.out_dim))
    hooked = model(px, ids, mask, labels, mar_vector=torch.randn(2, model.mar.out_dim))
    assert torch.equal(base.logits, hooked.logits)
    with torch.no_grad():
        model.mar_head.weight.normal_()
    moved = model(px, ids, mask, labels, mar_vector=torch.randn(2, model.mar.out_dim))
    assert not torch.allclose(base.logits, moved.logits)  # the hook does reach the logits


def test_batched_predict_action_equals_single_calls(tiny):
    """Three observations in one batch (padded prompts of three lengths) decode the actions they decode alone.
    The random model's argmax lands on text ids, which decode to the extreme bins, for every input alike: with
    the ordinal action rows it picks action bins, which differ from observation to observation."""
    toy_curriculum.ordinal_action_rows(tiny)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (3, 64, 64, 3), dtype=np.uint8)
    instructions = ["put the red bowl on the plate", "stack the boxes", "push the blue plate to the left edge"]
    batched = tiny.predict_action(images, instructions)
    single = np.stack([tiny.predict_action(images[i], instructions[i]) for i in range(3)])
    assert batched.shape == single.shape == (3, 7)
    assert len({tuple(row) for row in single}) == 3, single  # the rows differ: a mix-up between them would show
    assert np.all(np.abs(single) < 0.99), single  # none at the bins' extremes (+-0.996), where text ids decode
    for d in range(7):
        np.testing.assert_allclose(batched[:, d], single[:, d], atol=1e-6, err_msg=f"action dimension {d}")


def test_the_memory_predict_action_caches_serves_inference_only(tiny):
    """predict_action runs in inference mode and caches MAR's memory: a later call without gradient reuses it,
    and one with a gradient (eval mode) encodes the context again, so its gradients reach the context encoders
    (as they do in a model that never acted) instead of failing on the cached inference tensors."""
    model, fresh = mar_model(), mar_model()
    model.dataset_statistics = tiny.dataset_statistics
    model.predict_action(np.zeros((64, 64, 3), np.uint8), "pick up the cube")
    with torch.no_grad():
        assert model.context_memory() is model.context_memory()
    x_T = torch.randn(2, 128)
    for m in (model, fresh):
        m.mar_vector(x_T)[0].square().sum().backward()
    grad, want = (m.mar.deterministic.pair_mlp.get_submodule("0").weight.grad for m in (model, fresh))
    assert grad is not None and grad.abs().sum() > 0
    torch.testing.assert_close(grad, want, rtol=0, atol=0)


def test_predict_action_rejects_bad_images(tiny):
    with pytest.raises(ValueError, match=r"\(B, H, W, 3\)"):
        tiny.predict_action(np.zeros((2, 64, 64), np.uint8), ["a", "b"])


def test_unnorm_key_resolution():
    stats = {"libero_spatial_no_noops": {}, "libero_goal": {}}
    assert mv.resolve_unnorm_key(stats, "libero_spatial") == "libero_spatial_no_noops"
    assert mv.resolve_unnorm_key(stats, "libero_goal") == "libero_goal"
    with pytest.raises(KeyError, match="libero_goal"):
        mv.resolve_unnorm_key(stats, None)
    with pytest.raises(KeyError, match="available"):
        mv.resolve_unnorm_key(stats, "bridge_orig")


# ---------------------------------------------------------------------------------------------------
# LoRA


def test_lora_starts_as_identity_and_merges_exactly():
    torch.manual_seed(0)
    model = mv.Llama(mv.MetaVLAConfig.tiny().llm).eval()
    ids = torch.randint(0, 500, (2, 10))
    with torch.no_grad():
        base = model(ids)
        mv.apply_lora(model, rank=4)
        assert torch.equal(model(ids), base)  # B = 0 at initialisation
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.normal_(std=0.05)
        adapted = model(ids)
        assert not torch.allclose(adapted, base)
        mv.merge_lora(model)
        assert not any("lora" in n for n, _ in model.named_parameters())
        torch.testing.assert_close(model(ids), adapted, atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------------------
# Checkpoints


def test_save_load_round_trip_is_bitwise(tiny, tmp_path):
    tiny.save_pretrained(tmp_path / "ckpt", max_shard_bytes=2_000_000)  # forces several shards
    assert (tmp_path / "ckpt" / loading.INDEX_FILE).exists()
    loaded = mv.MetaVLA.from_pretrained(tmp_path / "ckpt")
    a, b = tiny.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert loaded.dataset_statistics == tiny.dataset_statistics and loaded.config == tiny.config
    assert not list(tmp_path.glob(".ckpt.tmp-*"))  # the temporary directory was renamed into place


def test_mar_checkpoint_keeps_its_context_memory(tmp_path):
    """The context memory travels with the checkpoint: the loaded model's MAR gives the same output for the same
    queries, and an other memory would give another one (so the comparison can tell)."""
    torch.manual_seed(0)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(mar=True)).eval()
    model.set_context(torch.randn(12, 128), torch.randn(12, 14), torch.arange(14)[None].expand(12, 14) < 7)
    model.save_pretrained(tmp_path / "ckpt")
    loaded = mv.MetaVLA.from_pretrained(tmp_path / "ckpt").eval()
    assert len(loaded.context) == len(model.context) == 3
    for name, saved, read in zip(("x_C", "y_C", "y_mask"), model.context, loaded.context):
        assert saved.shape == read.shape and torch.equal(saved, read), name
    x_T = torch.randn(5, 128)
    with torch.no_grad():
        want, got = model.mar_vector(x_T)[0], loaded.mar_vector(x_T)[0]
        loaded.set_context(torch.randn(12, 128), *model.context[1:])
        other = loaded.mar_vector(x_T)[0]
    assert want.shape == (5, model.mar.out_dim) and torch.equal(got, want)
    assert not torch.allclose(other, want)


def test_truncated_and_mismatched_checkpoints_name_the_problem(tiny, tmp_path):
    tiny.save_pretrained(tmp_path / "ok")
    weights = tmp_path / "ok" / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(loading.CheckpointError, match=r"model\.safetensors: truncated"):
        mv.MetaVLA.from_pretrained(tmp_path / "ok")
    weights.write_bytes(data)
    cfg = json.loads((tmp_path / "ok" / "config.json").read_text())
    cfg["metavla"]["llm"]["layers"] = 2  # a checkpoint from a different config
    (tmp_path / "ok" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(loading.CheckpointError, match=r"unexpected key 'llm\.layers\.2\."):
        mv.MetaVLA.from_pretrained(tmp_path / "ok")
    with pytest.raises(loading.CheckpointError, match="nowhere: no such directory$"):
        mv.MetaVLA.from_pretrained(tmp_path / "nowhere")


def test_non_finite_weights_are_refused_by_file_and_key(tiny, tmp_path):
    """A NaN weight would still act (and evaluate to a quiet 0 %): loading names the file and the key. So does
    an infinity in the context memory, which does not pass through load_into."""
    with torch.no_grad():
        tiny.llm.norm.weight[3] = float("nan")
    tiny.save_pretrained(tmp_path / "nan")
    with pytest.raises(loading.CheckpointError,
                       match=r"nan/model\.safetensors: key 'llm\.norm\.weight' holds NaN or infinite"):
        mv.MetaVLA.from_pretrained(tmp_path / "nan")
    torch.manual_seed(0)
    model = mv.MetaVLA(mv.MetaVLAConfig.tiny(mar=True))
    x_C = torch.randn(4, 128)
    x_C[2, 5] = float("inf")
    model.set_context(x_C, torch.zeros(4, 14), torch.ones(4, 14, dtype=torch.bool))
    model.save_pretrained(tmp_path / "inf")
    with pytest.raises(loading.CheckpointError, match=r"context_memory\.safetensors: key 'x_C' holds NaN or infinite"):
        mv.MetaVLA.from_pretrained(tmp_path / "inf")


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
def test_check_finite_finds_each_kind_of_non_finite_value_anywhere(dtype):
    """check_finite reads a tensor's smallest and largest value: NaN, +inf and -inf are caught at the first, a
    middle and the last element; the largest finite numbers of the dtype, an empty tensor and integers pass."""
    big = torch.finfo(dtype).max
    finite = torch.tensor([big, -big, 0.0, 1.5] * 25, dtype=dtype)  # (100,)
    assert loading.check_finite(finite, "f", "k") is finite
    loading.check_finite(torch.empty(0, 3, dtype=dtype), "f", "empty")
    loading.check_finite(torch.tensor([2**31 - 1, -5]), "f", "ints")
    for bad in (float("nan"), float("inf"), -float("inf")):
        for at in (0, 57, 99):
            t = finite.clone().view(4, 25)
            t.view(-1)[at] = bad
            with pytest.raises(loading.CheckpointError, match="f: key 'k' holds NaN or infinite values"):
                loading.check_finite(t, "f", "k")


# A save, killed at each of its points (atomic_directory's steps 1-5): `write` raising, a rename raising, the
# removal of the old copy raising. A killed process cleans nothing up, so shutil.rmtree does nothing meanwhile.
KILL_POINTS = {  # point -> the checkpoint a reader finds afterwards (A: the one before, B: the one being saved)
    "write": "A", "rename to .checkpoint.new": "A", "rename to .checkpoint.old": "A", "rename to checkpoint": "B",
    "remove .checkpoint.old": "B"}


class Killed(BaseException):
    """The process dies here."""


def write_version(text):
    def write(tmp):
        (tmp / "version.txt").write_text(text)
        if text == "B (killed while writing)":
            raise Killed
    return write


def save_killed_at(path, point, monkeypatch, save=None):
    """Run `save` (default: a save of version B) with the process killed at `point`."""
    rename = os.rename

    def killing_rename(src, dst):
        if point == f"rename to {os.path.basename(dst)}":
            raise Killed
        rename(src, dst)

    def killing_rmtree(target, ignore_errors=False):
        old = os.path.basename(target) == ".checkpoint.old" and os.path.exists(target)
        if point == "remove .checkpoint.old" and old:
            raise Killed
    with monkeypatch.context() as m:
        m.setattr(os, "rename", killing_rename)
        m.setattr(shutil, "rmtree", killing_rmtree)
        with pytest.raises(Killed):
            if save is not None:
                save()
            else:
                loading.atomic_directory(path, write_version("B (killed while writing)" if point == "write" else "B"))


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_a_save_killed_at_any_point_leaves_a_checkpoint(tmp_path, monkeypatch, point):
    """Wherever the save is killed, a reader finds a complete checkpoint (the old one, or the new one once it is
    complete), and the next save replaces it and leaves nothing beside it (no .tmp-*, .new or .old)."""
    path = tmp_path / "checkpoint"
    loading.atomic_directory(path, write_version("A"))
    save_killed_at(path, point, monkeypatch)
    assert (loading.resolve_path(path) / "version.txt").read_text().startswith(KILL_POINTS[point])
    loading.atomic_directory(path, write_version("C"))
    assert (path / "version.txt").read_text() == "C"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint"]


def test_a_model_killed_between_the_renames_still_loads(tiny, tmp_path, monkeypatch):
    """The crash that left no checkpoint/ at all (between steps 3 and 4): from_pretrained finds the new copy;
    had only the previous good copy (.old) been left, it finds that."""
    path = tmp_path / "checkpoint"
    tiny.save_pretrained(path)
    first = tiny.llm.norm.weight.detach().clone()
    with torch.no_grad():
        tiny.llm.norm.weight.fill_(2.0)
    save_killed_at(path, "rename to checkpoint", monkeypatch, lambda: tiny.save_pretrained(path))
    assert not path.exists()
    assert torch.equal(mv.MetaVLA.from_pretrained(path).llm.norm.weight, tiny.llm.norm.weight)
    shutil.rmtree(path)  # now .checkpoint.old alone remains
    assert torch.equal(mv.MetaVLA.from_pretrained(path).llm.norm.weight, first)
