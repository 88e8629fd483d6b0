"""Real OpenVLA weights into our code, proven on a small checkpoint in the exact openvla-7b layout.

`openvla_fixture.py` writes the checkpoint (real timm tower architectures, fused projector, transformers
Llama with the 32064-token vocabulary, random bf16 weights in shards) and rebuilds OpenVLA's composition
from it with timm + transformers only. Here:

  1. the fixture itself: files, index, key names, config fields, tokenizer ids, tower architecture,
     and the reference composition's own invariants (these need no code of ours);
  2. `metavla.MetaVLA.from_pretrained` on that directory: logits equal the reference within 1e-3 (fp32
     from the same bf16 weights), greedy actions equal the reference's tokens un-normalised as
     OpenVLA's action_tokenizer.py does, `unnorm_key` resolution as OpenVLA's LIBERO evaluation does it;
  3. strict loading: a renamed, missing, reshaped or unexpected tensor is an error naming the key.

Peak memory while loading (<= 1.2 x checkpoint size) is measured in bench.py, not here.
CPU only, no network; about 30-40 s on two shared cores (a third of it importing transformers and timm).
"""

import json
import re
import shutil
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the flat repo root, however pytest is run

import openvla_fixture as of  # noqa: E402

INSTRUCTIONS = ["Pick up the Ketchup and place it in the basket", "put the black bowl on the plate"]
IMAGE_HW = (40, 52)  # any size, not square: the model resizes to image_sizes itself
ACTION_DIM = 7


def scene_images(n: int = 2) -> np.ndarray:  # (n, H, W, 3) uint8, upright
    """Non-uniform images, so that every resize and crop shows: noise over a colour gradient."""
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:IMAGE_HW[0], 0:IMAGE_HW[1]]
    base = np.stack([xx * 4, yy * 5, (xx + yy) * 2], -1)
    frames = [np.clip(base + rng.integers(-60, 61, base.shape) + 40 * k, 0, 255) for k in range(n)]
    return np.stack(frames).astype(np.uint8)


def expected_tensor_count(dino_depth: int, siglip_depth: int, llm_layers: int) -> int:
    """Tensors of an OpenVLA checkpoint (see of.KEY_TEMPLATES): 982 for openvla-7b (24, 27, 32)."""
    dino = 5 + 14 * dino_depth + 2  # cls, reg, pos, patch w/b; 14 per block; final norm
    siglip = 3 + 12 * siglip_depth + 2 + 13  # pos, patch w/b; 12 per block; final norm; attn_pool
    return dino + siglip + 6 + (3 + 9 * llm_layers)  # projector; embed, 9 per layer, norm, lm_head


def raises_naming(key_pattern):
    """A loading error whose message names the key (CheckpointError is a ValueError; KeyError allowed)."""
    return pytest.raises((ValueError, KeyError), match=key_pattern)


# ------------------------------------------------------------------------------------------------------
# Fixtures (session-scoped: the checkpoint is built once, about 2 s)
# ------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def ckpt(tmp_path_factory) -> dict:
    return of.make_openvla_checkpoint(tmp_path_factory.mktemp("openvla") / "openvla-7b-small", seed=0)


@pytest.fixture(scope="session")
def ckpt_dir(ckpt) -> Path:
    return Path(ckpt["dir"])


@pytest.fixture(scope="session")
def pretrained_dir(ckpt_dir, tmp_path_factory) -> Path:
    """openvla-7b's own layout: no dataset_statistics.json, config.json norm_stats with several keys."""
    d = tmp_path_factory.mktemp("openvla_pretrained") / "openvla-7b-small"
    shutil.copytree(ckpt_dir, d)
    (d / "dataset_statistics.json").unlink()
    return d


@pytest.fixture(scope="session")
def reference(ckpt_dir):
    return of.load_reference(ckpt_dir)


@pytest.fixture(scope="session")
def reference_actions(ckpt_dir, reference) -> dict:
    """Per (image, instruction): the reference's 7 greedy tokens, with OpenVLA's LIBERO centre crop ("tokens",
    the fine-tuned checkpoint's default) and without ("uncropped", the base checkpoint's)."""
    out = {"tokens": [], "uncropped": []}
    for image, instruction in zip(scene_images(), INSTRUCTIONS):
        ids = torch.tensor([of.reference_prompt_ids(ckpt_dir, instruction)])
        for key, crop in (("tokens", True), ("uncropped", False)):
            pv = of.reference_pixel_values(ckpt_dir, image, center_crop=crop)
            out[key].append(of.reference_generate(reference, pv, ids, ACTION_DIM)[0].numpy())
    return {k: np.stack(v) for k, v in out.items()}  # (2, 7) each


def stats(key: str) -> dict:
    return {**of.PRETRAINING_NORM_STATS, **of.FINETUNE_NORM_STATS}[key]["action"]


def load_ours(path, dtype=torch.float32):
    from metavla import MetaVLA

    model = MetaVLA.from_pretrained(path, dtype=dtype)
    return model.eval()


@pytest.fixture(scope="session")
def model(ckpt_dir):
    return load_ours(ckpt_dir)


# ------------------------------------------------------------------------------------------------------
# 1. The fixture: the exact layout, and the reference composition (no code of ours involved)
# ------------------------------------------------------------------------------------------------------


def test_files_shards_and_index_account_for_every_tensor(ckpt, ckpt_dir):
    from safetensors import safe_open

    for name in ("config.json", "preprocessor_config.json", "dataset_statistics.json", "tokenizer.model",
                 "tokenizer_config.json", "special_tokens_map.json", "added_tokens.json", "generation_config.json",
                 "model.safetensors.index.json"):
        assert (ckpt_dir / name).is_file(), name
    index = json.loads((ckpt_dir / "model.safetensors.index.json").read_text())
    shards = sorted(p.name for p in ckpt_dir.glob("model-*-of-*.safetensors"))
    assert len(shards) >= 2 and shards == sorted(set(index["weight_map"].values())) == ckpt["shards"]
    seen, total = {}, 0
    for shard in shards:
        with safe_open(str(ckpt_dir / shard), framework="pt") as f:
            assert f.metadata() == {"format": "pt"}
            for key in f.keys():
                assert key not in seen, f"{key} is stored in both {seen[key]} and {shard}"
                seen[key] = shard
                t = f.get_tensor(key)
                assert t.dtype == torch.bfloat16, key
                total += t.numel() * t.element_size()
    assert seen == index["weight_map"]  # every stored tensor listed once, in the shard that holds it
    assert index["metadata"]["total_size"] == total == ckpt["total_size"]
    assert len(seen) == ckpt["n_tensors"] == expected_tensor_count(4, 5, 2)
    assert expected_tensor_count(24, 27, 32) == 982  # openvla-7b's model.safetensors.index.json


def test_every_key_instantiates_one_openvla_template(ckpt_dir):
    keys = json.loads((ckpt_dir / "model.safetensors.index.json").read_text())["weight_map"]
    templates = {k: of.key_template(k) for k in keys}
    assert [k for k, t in templates.items() if t is None] == []
    assert set(templates.values()) == set(of.KEY_TEMPLATES)  # and every template occurs
    assert not any(k.endswith(".gamma") for k in keys)  # LayerScale renamed by OpenVLA's converter
    assert not any("rotary" in k for k in keys)  # no RoPE buffers are stored


def test_config_json_preprocessor_and_statistics_fields(ckpt, ckpt_dir):
    config = json.loads((ckpt_dir / "config.json").read_text())
    assert config["timm_model_ids"] == ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"]
    assert config["timm_override_act_layers"] == [None, None]
    assert config["image_sizes"] == [56, 56] and config["image_resize_strategy"] == "resize-naive"
    assert (config["n_action_bins"], config["pad_to_multiple_of"], config["pad_token_id"]) == (256, 64, 32000)
    assert config["model_type"] == "openvla" and config["architectures"] == ["OpenVLAForActionPrediction"]
    assert config["arch_specifier"] == "no-align+fused-gelu-mlp" and config["use_fused_vision_backbone"] is True
    assert config["llm_backbone_id"] == "llama2-7b-pure" and "auto_map" in config
    text = config["text_config"]
    assert text["vocab_size"] == 32064 and text["model_type"] == "llama"
    assert set(config["norm_stats"]) == {"bridge_orig", "fractal20220817_data"}

    pre = json.loads((ckpt_dir / "preprocessor_config.json").read_text())
    assert pre["input_sizes"] == [[3, 56, 56]] * 2 and pre["interpolations"] == ["bicubic"] * 2
    assert pre["means"][0] == [0.485, 0.456, 0.406] and pre["stds"][1] == [0.5, 0.5, 0.5]
    dino_norm = pre["tvf_normalize_params"][0]  # bf16-rounded, as openvla-7b's config.json
    assert dino_norm["mean"] == [0.484375, 0.455078125, 0.40625]
    assert dino_norm["std"] == [0.228515625, 0.2236328125, 0.224609375]
    assert pre["tvf_resize_params"][0] == {"antialias": True, "interpolation": 3, "max_size": None, "size": [56, 56]}

    ds = json.loads((ckpt_dir / "dataset_statistics.json").read_text())
    action = ds["libero_object_no_noops"]["action"]
    assert set(action) == {"mean", "std", "min", "max", "q01", "q99", "mask"}
    assert action["mask"] == [True] * 6 + [False]
    assert {"num_transitions", "num_trajectories"} <= set(ds["libero_object_no_noops"])
    assert json.loads((ckpt_dir / "added_tokens.json").read_text()) == {"<PAD>": 32000}


def test_text_config_is_the_converters(ckpt_dir):
    """transformers 4.40.1 wrote only the fields that differ from LlamaConfig's defaults: openvla-7b's four."""
    text = json.loads((ckpt_dir / "config.json").read_text())["text_config"]
    assert text == {"model_type": "llama", "pad_token_id": 32000, "torch_dtype": "bfloat16", "vocab_size": 32064}


def assert_logits_match_the_reference(model, ckpt_dir, info, seed, instruction):
    """Our logits against OpenVLA's reference composition of the same checkpoint, on random pixels."""
    g = torch.Generator().manual_seed(seed)
    pv = torch.randn(1, 6, info["image_size"], info["image_size"], generator=g)
    ids = torch.tensor([of.reference_prompt_ids(ckpt_dir, instruction)])
    with torch.no_grad():
        ours = model(pv, ids).logits.float()
    torch.testing.assert_close(ours, of.reference_forward(ckpt_dir, pv, ids), rtol=0, atol=1e-3)


def test_a_fully_written_text_config_with_grouped_query_attention_loads(tmp_path):
    """A config that names every field (a later transformers writes them all) loads too, GQA included."""
    info = of.make_openvla_checkpoint(tmp_path / "full", seed=1, llm_hidden=64, llm_heads=4, llm_kv_heads=2,
                                      full_text_config=True, llm_backbone_id="mistral-v0.1-7b-pure")  # a GQA backbone
    text = json.loads((tmp_path / "full" / "config.json").read_text())["text_config"]
    assert (text["num_attention_heads"], text["num_key_value_heads"], text["hidden_size"]) == (4, 2, 64)
    model = load_ours(tmp_path / "full")
    assert (model.config.llm.heads, model.config.llm.kv_heads, model.config.llm.hidden) == (4, 2, 64)
    assert_logits_match_the_reference(model, tmp_path / "full", info, seed=5, instruction=INSTRUCTIONS[0])


def test_a_text_config_as_openvlas_save_pretrained_writes_it_loads_with_its_own_sizes(tmp_path):
    """OpenVLAConfig + save_pretrained on a 3-layer, 4-head Llama writes every size into text_config while
    llm_backbone_id still says llama2-7b-pure (32 heads). OpenVLA's from_pretrained uses text_config's sizes
    (`LlamaConfig(**text_config)`); so do we, with a warning that the backbone id disagrees."""
    info = of.make_openvla_checkpoint(tmp_path / "saved", seed=2, llm_hidden=64, llm_layers=3, llm_heads=4,
                                      llm_kv_heads=4, full_text_config=True, llm_backbone_id="llama2-7b-pure")
    config = json.loads((tmp_path / "saved" / "config.json").read_text())
    assert config["llm_backbone_id"] == "llama2-7b-pure" and config["text_config"]["num_attention_heads"] == 4
    with pytest.warns(UserWarning,
                      match=r"text_config 'num_attention_heads' is 4, llm_backbone_id 'llama2-7b-pure' has 32"):
        model = load_ours(tmp_path / "saved")
    assert (model.config.llm.heads, model.config.llm.layers, model.config.llm.hidden) == (4, 3, 64)
    assert_logits_match_the_reference(model, tmp_path / "saved", info, seed=6, instruction=INSTRUCTIONS[1])


def test_the_released_minimal_text_config_loads_without_a_warning(ckpt_dir):
    """openvla-7b's four-field text_config: heads from llm_backbone_id (32), sizes from the weights."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model = load_ours(ckpt_dir)
    assert model.config.llm.heads == 32 and model.config.llm.hidden == 128


@pytest.mark.parametrize("edit, pattern", [
    ({"text_config": {"hidden_size": 4096}},
     r"config\.json: text_config 'hidden_size' is 4096, but the weights have 128"),
    ({"text_config": {"num_hidden_layers": 32}}, r"'num_hidden_layers' is 32, but the weights have 2"),
    ({"llm_backbone_id": "llama2-13b-pure"}, r"config\.json: text_config: .*heads 40"),  # 13B's 40 heads: 128 / 40
])
def test_config_fields_that_contradict_the_weights_are_named(edit, pattern, ckpt_dir, tmp_path):
    bad = tmp_path / "bad_config"
    shutil.copytree(ckpt_dir, bad)
    config = json.loads((bad / "config.json").read_text())
    config["text_config"].update(edit.pop("text_config", {}))
    config.update(edit)
    (bad / "config.json").write_text(json.dumps(config))
    with raises_naming(pattern):
        load_ours(bad)


def test_sentencepiece_model_has_llama2_ids(ckpt, ckpt_dir):
    sp = of._sentencepiece(ckpt_dir)
    facts = of.LLAMA2_TOKENIZER
    for piece in ("<unk>", "<s>", "</s>", "<0x00>", "<0x0A>", "<0xFF>"):
        assert sp.piece_to_id(piece) == facts[piece], piece
    assert (sp.unk_id(), sp.bos_id(), sp.eos_id()) == (0, 1, 2)
    lone = sp.piece_to_id("\u2581")
    assert sp.id_to_piece(lone) == "\u2581" and lone == ckpt["sentencepiece"]["lone_space_id"]
    assert sp.encode("Out: ")[-1] == lone  # training text "Out: " + actions ends in the lone space (29871)
    prompt = of.PROMPT.format(INSTRUCTIONS[0].lower())
    ids = sp.encode(prompt)
    assert facts["<0x0A>"] in ids and sp.decode(ids) == prompt  # "\n" by byte fallback, lossless round trip
    ref_ids = of.reference_prompt_ids(ckpt_dir, INSTRUCTIONS[0])
    assert ref_ids[0] == 1 and ref_ids[-1] == lone and ref_ids[1:-1] == ids
    assert sp.get_piece_size() < of.ACTION_TOKEN_IDS.start  # action ids never collide with text pieces


def test_small_towers_have_the_real_architectures():
    """Built on the meta device, the real towers differ from ours in sizes only."""
    # openvla-7b's timm towers
    real_sizes = {of.TIMM_MODEL_IDS[0]: (1024, 24, 4096), of.TIMM_MODEL_IDS[1]: (1152, 27, 4304)}
    for timm_id, width, depth in ((of.TIMM_MODEL_IDS[0], 64, 4), (of.TIMM_MODEL_IDS[1], 96, 5)):
        real_width, real_depth, real_mlp = real_sizes[timm_id]
        real = of.make_tower(timm_id, image_size=224, width=real_width, depth=real_depth, device="meta")
        small = of.make_tower(timm_id, image_size=56, width=width, depth=depth)
        assert of.tower_structure(small) == of.tower_structure(real), timm_id
        assert real.blocks[0].mlp.fc1.out_features == real_mlp
        assert real.patch_embed.num_patches == 256 and small.patch_embed.num_patches == 16


def test_reference_consumes_every_tensor_and_follows_openvla(ckpt, ckpt_dir, reference):
    n_ref = sum(p.numel() for p in reference.parameters())
    assert n_ref == ckpt["n_params"]  # strict loads: every stored tensor is a parameter of the reference

    g = torch.Generator().manual_seed(1)
    pv = torch.randn(2, 6, 56, 56, generator=g)
    ids = torch.tensor([of.reference_prompt_ids(ckpt_dir, INSTRUCTIONS[0])] * 2)
    logits = of.reference_forward(reference, pv, ids)
    P, T = ckpt["n_patches"], ids.shape[1]
    assert logits.shape == (2, 1 + P + T - 1, of.LLM_VOCAB) and torch.isfinite(logits).all()

    # features: blocks[:L-1] (block L-2's output), no final norm, DINO's [cls + 4 registers] dropped
    def manual(tower, img, n_prefix):
        x = tower.norm_pre(tower._pos_embed(tower.patch_embed(img)))
        for block in tower.blocks[:-1]:
            x = block(x)
        return x[:, n_prefix:]

    with torch.no_grad():
        f = torch.cat([manual(reference.featurizer, pv[:, :3], 5), manual(reference.fused_featurizer, pv[:, 3:], 0)], 2)
        torch.testing.assert_close(reference.patch_features(pv), f, rtol=0, atol=0)

    # patches sit after <s>: the BOS position cannot see the image (causal), every later one does
    pv2 = pv.clone()
    pv2[:, :3] += 0.5  # DINO channels only
    logits2 = of.reference_forward(reference, pv2, ids)
    torch.testing.assert_close(logits2[:, 0], logits[:, 0], rtol=0, atol=1e-6)
    assert (logits2[:, -1] - logits[:, -1]).abs().max() > 1e-2
    pv3 = pv.clone()
    pv3[:, 3:] += 0.5  # SigLIP channels only
    assert (of.reference_forward(reference, pv3, ids)[:, -1] - logits[:, -1]).abs().max() > 1e-2

    # greedy decoding with transformers' KV cache equals full recomputation
    cached = of.reference_generate(reference, pv, ids, ACTION_DIM)
    assert torch.equal(cached, of.reference_generate(reference, pv, ids, ACTION_DIM, use_cache=False))


def test_reference_actions_exercise_the_bin_arithmetic(reference_actions):
    tokens = reference_actions["tokens"]
    assert tokens.shape == (2, ACTION_DIM) and np.isin(tokens, list(of.ACTION_TOKEN_IDS)).all()
    assert not np.array_equal(tokens[0], tokens[1])  # the two observations lead to different actions
    a = of.reference_unnormalize(tokens[0], stats(of.FINETUNE_KEY))
    q01, q99 = np.array(stats(of.FINETUNE_KEY)["q01"]), np.array(stats(of.FINETUNE_KEY)["q99"])
    assert ((a[:6] >= q01[:6]) & (a[:6] <= q99[:6])).all() and -1 < a[6] < 1  # gripper stays normalised
    # OpenVLA action_tokenizer.py: 31872 -> 0.0, 31999 -> -0.99608, 31744 and 31745 -> +0.99608
    centre = of.reference_unnormalize([31872, 31999, 31744, 31745],
                                      {"q01": [0] * 4, "q99": [1] * 4, "mask": [False] * 4})
    np.testing.assert_allclose(centre, [0.0, -0.99608, 0.99608, 0.99608], atol=1e-5)


# ------------------------------------------------------------------------------------------------------
# 2. Our model on the OpenVLA directory: parity with the reference
# ------------------------------------------------------------------------------------------------------


def teacher_forced_ids(ckpt_dir) -> torch.Tensor:
    """(2, T): two prompts of equal length, each followed by 7 action tokens and </s> (a training row)."""
    rows = []
    g = torch.Generator().manual_seed(2)
    prompt = of.reference_prompt_ids(ckpt_dir, INSTRUCTIONS[0])
    for r in range(2):
        ids = list(prompt) if r == 0 else [1] + torch.randint(3, 700, (len(prompt) - 1,), generator=g).tolist()
        actions = torch.randint(of.ACTION_TOKEN_IDS.start, of.ACTION_TOKEN_IDS.stop, (ACTION_DIM,), generator=g)
        rows.append(ids + actions.tolist() + [2])
    return torch.tensor(rows)


def test_logits_equal_the_reference_composition(ckpt, ckpt_dir, model, reference):
    assert all(p.dtype == torch.float32 for p in model.parameters() if p.is_floating_point())
    g = torch.Generator().manual_seed(3)
    pv = torch.randn(2, 6, 56, 56, generator=g)
    ids = teacher_forced_ids(ckpt_dir)
    with torch.no_grad():
        ours = model(pv, ids).logits.float()
    ref = of.reference_forward(reference, pv, ids)
    assert ours.shape == ref.shape == (2, ckpt["n_patches"] + ids.shape[1], of.LLM_VOCAB)
    torch.testing.assert_close(ours, ref, rtol=0, atol=1e-3)


def test_pixels_equal_openvlas_for_both_kinds_of_checkpoint(ckpt_dir, pretrained_dir, model):
    """A fine-tune crops as run_libero_eval.py does, the base model does not; then the HF processor's pixels."""
    images = scene_images()
    base = load_ours(pretrained_dir)
    want = of.reference_pixel_values(pretrained_dir, images, center_crop=False)
    torch.testing.assert_close(base.preprocess(images), want, atol=1e-6, rtol=0)
    ours, ref = model.preprocess(images), of.reference_pixel_values(ckpt_dir, images, center_crop=True)
    levels = (ours - ref)[:, 3:] * 0.5 * 255  # SigLIP's channels: std 0.5, in uint8 levels
    assert levels.abs().max() <= 1 + 1e-3 and (levels.abs() > 0.5).float().mean() < 1e-3  # float32 rounding order only
    assert not torch.allclose(ours, base.preprocess(images))  # the crop does change the pixels


def test_checkpoint_center_crop_is_the_crop_each_kind_loads_with(ckpt_dir, pretrained_dir, model):
    """evaluate.py's --center-crop auto reads metavla.checkpoint_center_crop without the weights: it names the crop
    that from_pretrained then applies, on for the fine-tune layout and off for the base one."""
    from metavla import checkpoint_center_crop

    assert checkpoint_center_crop(ckpt_dir)[0] is model.config.center_crop is True
    assert checkpoint_center_crop(pretrained_dir)[0] is load_ours(pretrained_dir).config.center_crop is False


def test_greedy_actions_equal_the_reference(ckpt_dir, model, reference_actions):
    """One observation at a time (OpenVLA's only mode). Distinct action ids give distinct values here
    (q01 < q99 on masked dims; the gripper is the bin centre itself), so equal actions = equal tokens."""
    images = scene_images()
    for i, instruction in enumerate(INSTRUCTIONS):
        ours = model.predict_action(images[i:i + 1], [instruction], unnorm_key=of.FINETUNE_KEY)
        expected = of.reference_unnormalize(reference_actions["tokens"][i], stats(of.FINETUNE_KEY))
        assert ours.shape == (1, ACTION_DIM)
        np.testing.assert_allclose(ours[0], expected, rtol=0, atol=1e-5, err_msg=instruction)


def test_batched_prediction_equals_one_at_a_time(model, reference_actions):
    """The two prompts differ in length, so the batch needs padding that changes nothing."""
    ours = model.predict_action(scene_images(), INSTRUCTIONS, unnorm_key=of.FINETUNE_KEY)
    expected = np.stack([of.reference_unnormalize(t, stats(of.FINETUNE_KEY)) for t in reference_actions["tokens"]])
    np.testing.assert_allclose(ours, expected, rtol=0, atol=1e-5)


def test_single_observation_gives_one_action(model, reference_actions):
    image = scene_images()[:1][0]  # (H, W, 3)
    ours = model.predict_action(image, INSTRUCTIONS[0], unnorm_key=of.FINETUNE_KEY)
    assert ours.shape == (ACTION_DIM,)
    np.testing.assert_allclose(ours, of.reference_unnormalize(reference_actions["tokens"][0], stats(of.FINETUNE_KEY)),
                               rtol=0, atol=1e-5)


# ------------------------------------------------------------------------------------------------------
# 2b. unnorm_key: the suite name, then <suite>_no_noops (run_libero_eval.py); otherwise list the keys
# ------------------------------------------------------------------------------------------------------


def test_suite_name_resolves_to_its_no_noops_statistics(model, reference_actions):
    image, tokens = scene_images()[:1], reference_actions["tokens"][0]
    by_suite = model.predict_action(image, INSTRUCTIONS[:1], unnorm_key="libero_object")
    by_key = model.predict_action(image, INSTRUCTIONS[:1], unnorm_key="libero_object_no_noops")
    expected = of.reference_unnormalize(tokens, stats("libero_object_no_noops"))
    np.testing.assert_allclose(by_suite[0], expected, rtol=0, atol=1e-5)
    np.testing.assert_allclose(by_key[0], expected, rtol=0, atol=1e-5)


def test_exact_key_wins_over_no_noops(ckpt_dir, tmp_path, reference_actions):
    """Released LIBERO checkpoints key by suite name; when both exist the exact name is used."""
    d = tmp_path / "both_keys"
    shutil.copytree(ckpt_dir, d)
    plain = json.loads(json.dumps(of.FINETUNE_NORM_STATS[of.FINETUNE_KEY]))
    plain["action"]["q99"] = [q + 0.5 for q in plain["action"]["q99"]]  # different from the _no_noops ones
    (d / "dataset_statistics.json").write_text(json.dumps({"libero_object": plain, **of.FINETUNE_NORM_STATS}))
    model = load_ours(d)
    image, tokens = scene_images()[:1], reference_actions["tokens"][0]
    np.testing.assert_allclose(model.predict_action(image, INSTRUCTIONS[:1], unnorm_key="libero_object")[0],
                               of.reference_unnormalize(tokens, plain["action"]), rtol=0, atol=1e-5)
    np.testing.assert_allclose(model.predict_action(image, INSTRUCTIONS[:1], unnorm_key="libero_object_no_noops")[0],
                               of.reference_unnormalize(tokens, stats(of.FINETUNE_KEY)), rtol=0, atol=1e-5)


def test_unknown_unnorm_key_lists_the_available_ones(model):
    with pytest.raises((KeyError, ValueError), match=r"libero_goal[\s\S]*libero_object_no_noops"):
        model.predict_action(scene_images()[:1], INSTRUCTIONS[:1], unnorm_key="libero_goal")


def test_pretrained_layout_reads_config_norm_stats(pretrained_dir, reference_actions):
    """openvla-7b: no dataset_statistics.json; config.json norm_stats has several keys, so none is ambiguous."""
    model = load_ours(pretrained_dir)
    image = scene_images()[:1]
    with pytest.raises((KeyError, ValueError), match=r"bridge_orig[\s\S]*fractal20220817_data"):
        model.predict_action(image, INSTRUCTIONS[:1])
    assert model.config.center_crop is False  # the base model acts on the whole frame; fine-tunes crop
    ours = model.predict_action(image, INSTRUCTIONS[:1], unnorm_key="bridge_orig")
    want = of.reference_unnormalize(reference_actions["uncropped"][0], stats("bridge_orig"))
    np.testing.assert_allclose(ours[0], want, rtol=0, atol=1e-5)


# ------------------------------------------------------------------------------------------------------
# 3. Strict loading: every key consumed or skipped by name; anything else is an error that names it
# ------------------------------------------------------------------------------------------------------

DAMAGE = {
    # the un-renamed timm LayerScale name: what a checkpoint that skipped OpenVLA's converter would hold
    "renamed": (dict(rename={"vision_backbone.featurizer.blocks.1.ls1.scale_factor":
                             "vision_backbone.featurizer.blocks.1.ls1.gamma"}),
                r"featurizer\.blocks\.1\.ls1\.(gamma|scale_factor)"),
    "missing": (dict(drop=["language_model.model.layers.1.post_attention_layernorm.weight"]),
                re.escape("language_model.model.layers.1.post_attention_layernorm.weight")),
    "wrong shape": (dict(replace={"projector.fc2.bias": torch.zeros(65)}), re.escape("projector.fc2.bias")),
    # an attention bias (Qwen-style LLMs have one; Llama-2 has none) must not be dropped silently
    "unexpected": (dict(add={"language_model.model.layers.0.self_attn.q_proj.bias": torch.zeros(64)}),
                   re.escape("language_model.model.layers.0.self_attn.q_proj.bias")),
    "unexpected in the vision tower": (dict(add={"vision_backbone.fused_featurizer.blocks.0.ls1.scale_factor":
                                                 torch.ones(96)}),
                                       re.escape("vision_backbone.fused_featurizer.blocks.0.ls1.scale_factor")),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_checkpoint_fails_naming_the_key(damage, ckpt_dir, tmp_path):
    edits, key_pattern = DAMAGE[damage]
    bad = of.edit_checkpoint(ckpt_dir, tmp_path / "bad", **edits)
    with raises_naming(key_pattern):
        load_ours(bad)


def test_index_pointing_at_the_wrong_shard_fails_naming_the_key(ckpt_dir, tmp_path):
    bad = tmp_path / "bad_index"
    shutil.copytree(ckpt_dir, bad)
    index = json.loads((bad / "model.safetensors.index.json").read_text())
    key = "language_model.model.norm.weight"
    shards = sorted(set(index["weight_map"].values()))
    index["weight_map"][key] = next(s for s in shards if s != index["weight_map"][key])
    (bad / "model.safetensors.index.json").write_text(json.dumps(index))
    with raises_naming(re.escape(key)):
        load_ours(bad)


def test_edit_checkpoint_keeps_the_index_consistent(ckpt_dir, tmp_path):
    """The damage helper itself: only the named change, index and total_size in sync."""
    key = "projector.fc2.bias"
    width = of.read_checkpoint_tensors(ckpt_dir)[key].shape[0]  # the LLM width: fc2 and fc3 biases have it
    bad = of.edit_checkpoint(ckpt_dir, tmp_path / "edited", replace={key: torch.zeros(width + 1)},
                             drop=["projector.fc3.bias"])
    tensors = of.read_checkpoint_tensors(bad)
    index = json.loads((bad / "model.safetensors.index.json").read_text())
    assert set(tensors) == set(index["weight_map"])
    assert set(tensors) == set(of.read_checkpoint_tensors(ckpt_dir)) - {"projector.fc3.bias"}
    assert tensors[key].shape == (width + 1,)
    assert index["metadata"]["total_size"] == sum(t.numel() * t.element_size() for t in tensors.values())
    n_before = sum(t.numel() for t in of.read_checkpoint_tensors(ckpt_dir).values())
    assert sum(t.numel() for t in tensors.values()) == n_before - width + 1  # fc3.bias gone, fc2.bias one longer
