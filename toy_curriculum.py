"""The toy curriculum: what the tiny model needs around the paper's loop, and a released model brings along.

OpenVLA arrives with pre-trained vision towers and Llama-2's tokenizer; a tiny model trained from scratch on
the toy world has neither, and within minutes on a CPU it learns to act only with help (docs/tiny_run.md):
  * its text tokenizer: SentencePiece trained on the run's own instructions (`text_tokenizer`);
  * ordinal rows for the 256 action ids in its LM head and embedding, the bins' order (`ordinal_action_rows`);
  * stage 0: the vision tower pre-trained on the toy states, where each thing is (`pretrain_vision`);
  * plans: before each action the decoder names the gripper's position, the object it heads for and where
    that is (`plan_labels`, the labels; train.py puts them in the batch's tokens);
  * stage 1, for models without plans: "where should the gripper go?" questions (`pretrain_grounding`).

train.py calls text_tokenizer, ordinal_action_rows, check, before_training, plan_labels and batch_plans; none of this
runs for a real model (--init), and each part is refused on data that is not the toy world's.

References: Zawalski et al. 2024, embodied chain-of-thought (the plans); OpenVLA's prompt
(prismatic/vla/datasets/datasets.py); toy_world.py (the states, the expert's plan).
"""
from __future__ import annotations

import collections
import sys
import time
from typing import NamedTuple

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import data
import loop
import metavla as mv
import toy_world


class CurriculumError(ValueError):
    """A toy-only stage asked of data that is not the toy world's; train.py prints it as one line."""


# ----------------------------------------------------------------------------------------------------
# The tiny model's tokenizer

# 3 specials + 256 bytes + 30 kind names and HERE_PIECE (section "Plans") + the prompt templates' fixed parts
# (template_pieces) + merges: every word of the toy instructions is one piece, each kind's name too (431 suffice)
TINY_TEXT_VOCAB = 512


def text_tokenizer(suites: dict, aux: dict) -> mv.SentencePieceTokenizer:
    """The tiny model's tokenizer: SentencePiece (Llama-2's settings) trained on the prompts of the run's own
    instructions and on stage 1's questions about them (GROUND_PROMPT, below), which come out as whole-word pieces;
    other text still encodes, through byte fallback.

    Bytes would make a toy prompt about 90 tokens, against 11 here, and each training step dearer in proportion:
    in the same minutes a run would see fewer samples (docs/tiny_run.md has the measured steps).

    The text is OpenVLA's prompt, word for word; only the pieces are ours. The words around the instruction are
    the same in every prompt, so each template's two fixed parts are one piece each (`template_pieces`): the
    prompt is [BOS, "In: What action should the robot take to", instruction words, "?\nOut:", " "], 11 pieces
    for a typical toy instruction rather than 22, and a batch's sequence 45 tokens rather than 56."""
    instructions = {e.instruction.lower() for ds in [*suites.values(), *aux.values()] for e in ds.episodes}
    templates = (mv.PROMPT, GROUND_PROMPT)
    prompts = [template.format(text) for text in sorted(instructions) for template in templates]
    lines = [line for prompt in prompts for line in prompt.split("\n")]
    symbols = [kind_piece(k.name) for k in toy_world.KINDS] + [HERE_PIECE]  # each kind's name one piece (Plans)
    symbols += list(dict.fromkeys(piece for template in templates for piece in template_pieces(template)))
    return mv.SentencePieceTokenizer(mv.train_sentencepiece(lines, TINY_TEXT_VOCAB, symbols))


def template_pieces(template: str) -> tuple[str, str]:
    """A prompt template's text before and after the instruction, as SentencePiece writes them as pieces
    (spaces as U+2581, the dummy prefix in front): PROMPT -> ("\u2581In:\u2581What...\u2581to", "?\nOut:")."""
    head, tail = template.split("{}")
    return "\u2581" + head.strip().replace(" ", "\u2581"), tail


# ----------------------------------------------------------------------------------------------------
# Action embeddings: the bins' order, given at initialisation

ORDINAL_FREQUENCIES, ORDINAL_SCALE = 4, 0.5  # 4 frequencies, rows of norm 1 (the default Linear rows: about 0.6)


@torch.no_grad()
def ordinal_action_rows(model: mv.MetaVLA, scale: float = ORDINAL_SCALE, seed: int = 0) -> mv.MetaVLA:
    """Give the 256 action ids' rows of the LM head and of the input embedding an ordinal code, for a decoder
    trained from scratch (the tiny run; OpenVLA's rows come from Llama-2's last 256 pieces):

        row(v) = scale * sum_j [cos(w_j v) u_j + sin(w_j v) u'_j],   w_j = (pi / 2) 2^j,  j < 4,

    v the bin's centre in [-1, 1], u_j, u'_j fixed random orthonormal directions (C,). A hidden state
    h = a row(v*) then scores bin b with a scale^2 sum_j cos(w_j (v_b - v*)): highest at the bin of v*,
    lower the farther a bin lies from it. With random rows, a decoder must learn from data alone that
    bin 130 lies between bins 129 and 131, for each of the 256 bins; it learnt slowly (docs/design.md, "Action
    embeddings").
    """
    at, C = model.action_tokenizer, model.config.llm.hidden
    generator = torch.Generator().manual_seed(seed)
    basis, _ = torch.linalg.qr(torch.randn(C, 2 * ORDINAL_FREQUENCIES, generator=generator))  # (C, 2J)
    ids = torch.arange(at.begin_id + 1, model.config.base_vocab)  # (256,) the action ids
    v = torch.as_tensor(at.decode(ids.numpy()), dtype=torch.float32)  # (256,) their bins' centres
    w = torch.pi / 2 * 2.0 ** torch.arange(ORDINAL_FREQUENCIES)  # (J,)
    code = torch.cat([torch.cos(v[:, None] * w), torch.sin(v[:, None] * w)], dim=1)  # (256, 2J)
    rows = scale * code @ basis.T  # (256, C), each of norm scale * sqrt(J)
    for table in (model.llm.lm_head.weight, model.llm.embed_tokens.weight):
        table[ids] = rows.to(table)
    return model


# ----------------------------------------------------------------------------------------------------
# Stage 0 (toy world): pre-train the vision tower on the demos' states
#
# OpenVLA's towers arrive pre-trained (DINOv2, SigLIP). A tiny tower trained from scratch together with the
# decoder collapses instead: the action loss with every image swapped for another frame's equals the loss
# with the right images (docs/tiny_run.md, "Seeing"). The stand-in is a
# short supervised stage on what the toy demos store besides the frames, the world's state. Per patch: which
# things have their centre in it, where they are in table units, and the gripper's look
# (toy_world.patch_targets). A linear head reads them off the patch features and is dropped afterwards; with
# --freeze-vision the tower then stays as it is while the VLA trains on top of it.

XY_WEIGHT = 10.0  # the position L1 (table units; 0.02 is 1.3 px) next to the BCE and CE terms (nats)


def require_toy(suites: dict, flag: str) -> dict:
    """{dataset: its toy suite}, or `flag` refused in one line when a dataset is not a toy one (train() asks
    before any stage trains, in the order the stages run)."""
    aux_tasks = {t.name for t in toy_world.SUITES[toy_world.TOY_AUX]}  # an auxiliary dataset is one task
    found = {}
    for name in suites:
        suite = toy_world.TOY_AUX if name in aux_tasks else name
        if suite not in toy_world.SUITES or name == toy_world.TOY_AUX:
            raise CurriculumError(f"{flag}: {name} is not a toy-world dataset; stages 0 and 1 and the plan tokens "
                                  "learn from toy-world states (real models come pre-trained and emit actions alone: "
                                  "use --vision-steps 0 --plan-tokens 0)")
        found[name] = suite
    return found


def vision_samples(suites: dict, flag: str = "--vision-steps") -> tuple:
    """Every frame of the toy datasets (target suites, or auxiliary tasks) as (dataset, index, world of its task,
    stored state), and the set of object kinds their scenes hold. `flag`: the stage that asks, named when a
    dataset is not a toy one."""
    samples, worlds, kinds = [], {}, set()
    for name, suite in require_toy(suites, flag).items():
        ds = suites[name]
        tasks = {t.name: t for t in toy_world.SUITES[suite]}
        first = 0
        for episode in ds.episodes:
            world = worlds.setdefault(episode.task, toy_world.ToyWorld(tasks[episode.task]))
            states = ds.states(episode)  # (T, S)
            samples += [(ds, first + t, world, state) for t, state in enumerate(states)]
            first += len(states)
            world.set_state(states[0])  # an episode keeps its objects
            kinds.update(int(k) for k in world.kinds)
    return samples, kinds


def pretrain_vision(model: mv.MetaVLA, suites: dict, cfg, show: bool) -> dict:
    """Stage 0: `cfg.vision_steps` AdamW steps (the VLA's --lr) on the per-patch targets of random frames of the
    target suites, preprocessed as at evaluation. -> the last 50 steps' mean position errors, in frame pixels."""
    if len(model.towers) != 1:
        raise CurriculumError(f"--vision-steps: stage 0 pre-trains a single tower (the tiny model's), not "
                              f"{len(model.towers)}")
    samples, kinds = vision_samples(suites)
    c, frame = model.config, next(iter(suites.values())).image_shape[0]
    box = data.crop_boxes(1, train=False)[0].tolist() if c.center_crop else (0.0, 0.0, 1.0, 1.0)  # evaluation's crop
    # Slots: the gripper and each kind these suites' scenes hold. Slots that are never present would only dilute
    # the presence loss (BCE is a mean over slots): of all 31 slots, toy_goal's 6 would carry a fifth of it.
    slots = [0] + [1 + k for k in sorted(kinds)]
    grid, K = c.image_size // c.towers[0].patch_size, len(slots)
    device = model.llm.lm_head.weight.device
    head = nn.Linear(c.towers[0].dim, 3 * K + len(toy_world.LOOKS)).to(device)  # presence, x y, look per patch
    optimizer = loop.adamw(list(model.towers.parameters()) + list(head.parameters()), cfg)
    generator = torch.Generator().manual_seed(cfg.seed)
    t0, window = time.time(), collections.deque(maxlen=50)  # (loss, found, gripper px, object px) of recent steps

    def step(i):
        picks = [samples[i] for i in torch.randint(len(samples), (cfg.vision_batch_size,), generator=generator)]
        images = np.stack([ds.load([i])[0][0] for ds, i, _, _ in picks])  # (B, H, W, 3) upright
        targets = []
        for _, _, world, state in picks:
            world.set_state(state)
            present, xy, look = toy_world.patch_targets(world, frame, grid, box)
            targets.append((present[:, slots], xy[:, slots], look))
        # present (B, P, K), xy (B, P, K, 2), look (B, P)
        present, xy, look = (torch.as_tensor(np.stack(t)).to(device) for t in zip(*targets))
        out = head(model.patch_features(model.preprocess(images)))  # (B, P, 3K + 3)
        logits, xy_hat, look_logits = out[..., :K], out[..., K:3 * K].unflatten(-1, (K, 2)), out[..., 3 * K:]
        err = (xy_hat - xy).abs() * present[..., None]  # (B, P, K, 2), only where a thing is
        count = present.sum(1)  # (B, K): how many of each thing the frame shows (two bowls: 2)
        shown = count > 0
        # "Which patch is it in?", for each thing shown: a cross-entropy over the P patches (presence logits
        # softmaxed across patches; two alike share the target). The per-patch BCE alone left most kinds' patches
        # unfound: a rare kind is nearly as cheap "absent everywhere" as found (docs/tiny_run.md, "Seeing").
        where = -(F.log_softmax(logits, dim=1) * present).sum(1) / count.clamp(min=1)  # (B, K)
        loss = (F.binary_cross_entropy_with_logits(logits, present) + where[shown].mean()
                + XY_WEIGHT * err.sum() / (2 * present.sum())
                + F.cross_entropy(look_logits.flatten(0, 1), look.flatten(), ignore_index=mv.IGNORE_INDEX))
        found = present.gather(1, logits.detach().argmax(1, keepdim=True)).squeeze(1)[shown]  # argmax patch right?
        pixels = err.detach() * frame  # table units -> frame px, mean per axis below
        gripper_px = pixels[..., 0, :].sum().item() / (2 * present[..., 0].sum().item())
        object_px = pixels[..., 1:, :].sum().item() / (2 * present[..., 1:].sum().item())
        return loss, (loss.item(), found.mean().item(), gripper_px, object_px)

    def after(i, figures, lr, bar):
        window.append(figures)
        if (i + 1) % 25 == 0:
            _, found_share, gripper_px, object_px = np.mean(window, axis=0)
            bar.set_postfix(loss=f"{figures[0]:.3f}", found=f"{found_share:.0%}", gripper_px=f"{gripper_px:.2f}",
                            object_px=f"{object_px:.2f}")

    loop.run(optimizer, cfg.vision_steps, lambda i: loop.lr_at(cfg, i, cfg.vision_steps), step, after=after,
             desc="stage 0: vision", show=show)
    _, found_share, gripper_px, object_px = np.mean(window, axis=0)
    return {"vision_steps": cfg.vision_steps, "vision_seconds": round(time.time() - t0, 1),
            "vision_found": round(float(found_share), 3),
            "vision_gripper_px": round(float(gripper_px), 2), "vision_object_px": round(float(object_px), 2)}


# ----------------------------------------------------------------------------------------------------
# Plans (toy world): where the gripper is, what it heads for and where that is, named before each action
#
# After stage 0 the policy saw, but outside toy_goal (one fixed layout) it did not find the object its
# instruction names (docs/tiny_run.md, "Finding"). An action label says where
# the target is only near it: farther away dx, dy saturate at +-1 and carry just the direction. Embodied
# chain-of-thought training (Zawalski et al. 2024) has OpenVLA write grounded text before its action: the
# gripper's position, the objects' boxes, the next move. Here the decoder writes, before the action tokens, the
# gripper's x, y, the kind of object it heads for and that object's x, y (`--plan-tokens 5`); the action tokens
# attend to them. Positions are action bins; the kind is the word piece of its name, the same piece the
# instruction holds (text_tokenizer makes every kind's name one piece), so the token that asks "where is the
# red box?" of the patches is the red box's own. Each frame's plan is a label for the position itself, also far
# from the target. The kind as an action bin did no better than no kind: the ordinal rows make neighbouring
# bins alike.

HERE_PIECE = "<here>"  # the kind a plan names when the gripper's goal is where it already is (open first, or done)
PLAN_LAYOUTS = {2: "target x, y", 4: "gripper x, y, target x, y", 5: "gripper x, y, kind, target x, y"}


def kind_piece(name: str) -> str:
    """A toy object kind's name as the one word piece the tiny tokenizer makes of it: 'red box' ->
    '\u2581red\u2581box'."""
    return "\u2581" + name.replace(" ", "\u2581")


class Plans(NamedTuple):
    """One suite's plan labels, one row per frame (expert_plans)."""
    gripper: np.ndarray  # (N, 2) the gripper's x, y, table units mapped to the bins' [-1, 1]
    target: np.ndarray  # (N, 2) where it heads, the same units
    kind: np.ndarray  # (N,) int64: the index in toy_world.KINDS of the object there, -1 when it stays where it is


def expert_plans(suites: dict, flag: str) -> dict:
    """{suite: Plans}: for every frame, the gripper's position and where the scripted expert heads from it
    (toy_world.ToyExpert.plan: the object to pick up, or the destination of the one held), with that object's
    kind; a bimanual task: its first arm's. The plan tokens' labels (plan_labels) and stage 1's answer (the
    target). `flag` is named when a dataset is not a toy one."""
    samples, _ = vision_samples(suites, flag)
    plans = {name: Plans(np.zeros((len(ds), 2), np.float32), np.zeros((len(ds), 2), np.float32),
                         np.zeros(len(ds), np.int64)) for name, ds in suites.items()}
    for ds, index, world, state in samples:
        world.set_state(state)
        target, _, j = toy_world.ToyExpert.plan(world, 0)  # (2,) table units in [0, 1]
        p = plans[ds.name]
        p.gripper[index], p.target[index] = 2 * world.arm[0] - 1, 2 * target - 1
        p.kind[index] = world.kinds[j] if j >= 0 else -1
    return plans


def plan_ids(model: mv.MetaVLA, plans: Plans, n: int) -> np.ndarray:  # -> (N, n) int64
    """Frames' plans as the token ids the decoder writes (PLAN_LAYOUTS[n]): positions as action bins, the kind as
    the word piece of its name (HERE_PIECE for none)."""
    bins = model.action_tokenizer.encode  # (N, 2) in [-1, 1] -> (N, 2) action ids
    if n == 2:
        return bins(plans.target)
    if n == 4:
        return np.concatenate([bins(plans.gripper), bins(plans.target)], axis=1)
    names = [kind_piece(k.name) for k in toy_world.KINDS] + [HERE_PIECE]  # kind -1 picks the last
    sp = getattr(model.tokenizer, "sp", None)  # SentencePiece; a byte tokenizer has no word pieces
    pieces = np.array([sp.piece_to_id(name) for name in names]) if sp else None
    if pieces is None or np.any(pieces == sp.unk_id()):
        raise CurriculumError("--plan-tokens 5 names object kinds by the tiny tokenizer's word pieces "
                              "(toy_curriculum.text_tokenizer), which this model's tokenizer lacks; use "
                              "--plan-tokens 4")
    return np.concatenate([bins(plans.gripper), pieces[plans.kind][:, None], bins(plans.target)], axis=1)


def plan_labels(model: mv.MetaVLA, n: int, datasets: dict) -> dict:
    """{dataset: (N, n) token ids}: the plan tokens' labels of every frame of `datasets` (PLAN_LAYOUTS[n])."""
    return {name: plan_ids(model, p, n) for name, p in expert_plans(datasets, "--plan-tokens").items()}


def batch_plans(plans: dict | None, batch) -> np.ndarray | None:  # -> (B, n) the batch's plan labels
    """The plan labels of a data.Batch's frames, by their dataset and index; None without plans."""
    return None if plans is None else np.stack([plans[n][i] for n, i in zip(batch.datasets, batch.indices)])


# ----------------------------------------------------------------------------------------------------
# Stage 1 (toy world, models without plan tokens): the decoder learns where the gripper should go
#
# The plan's question asked once, before the VLA steps, from the states stored with the demos: "where should the
# gripper go to {instruction}?", answered with expert_plans' x, y. Its answers did not reach the policy as the plan
# tokens' do (docs/tiny_run.md), so the tiny run uses the plan tokens instead.

GROUND_PROMPT = "In: Where should the gripper go to {}?\nOut:"  # stage 1's question, in OpenVLA's prompt form


def pretrain_grounding(model: mv.MetaVLA, suites: dict, cfg, show: bool) -> dict:
    """Stage 1: `cfg.ground_steps` AdamW steps (the VLA's --lr and batch size) teaching the decoder to answer
    "In: Where should the gripper go to {instruction}?\nOut: " with a table position x, y as two action tokens
    and EOS, on random frames of the target suites. The answer is where the scripted expert heads from that
    frame (toy_world.ToyExpert.plan): the object to pick up, or the destination of the one held. MAR has no
    context yet and is bypassed. -> the last 50 steps' mean position error, in frame pixels."""
    answers_of = {name: p.target for name, p in expert_plans(suites, "--ground-steps").items()}  # (N, 2) each
    pool = [(name, i) for name, ds in suites.items() for i in range(len(ds))]  # every frame of every suite
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimizer = loop.adamw(trainable, cfg)
    generator = torch.Generator().manual_seed(cfg.seed + 1)
    device = model.llm.lm_head.weight.device
    frame = next(iter(suites.values())).image_shape[0]
    no_context = None if model.mar is None else torch.zeros(cfg.batch_size, model.mar.out_dim, device=device)  # m = 0
    t0, window = time.time(), collections.deque(maxlen=50)

    def step(i):
        picks = torch.randint(len(pool), (cfg.batch_size,), generator=generator).tolist()
        images, questions, answers = [], [], []
        for name, i in (pool[p] for p in picks):
            image, instruction, _, _ = suites[name].load([i])
            images.append(image[0])
            questions.append(instruction[0])
            answers.append(answers_of[name][i])
        ids, mask, labels = model.tokenize(questions, np.stack(answers), template=GROUND_PROMPT)
        out = model(model.preprocess(np.stack(images)), ids, mask, labels, mar_vector=no_context)  # (B, T, V) logits
        return out.loss, out

    def after(i, out, lr, bar):
        window.append(out.l1_loss.item() / 2 * frame)  # mean |error| of x, y in [-1, 1] -> table units -> px
        if (i + 1) % 25 == 0:
            bar.set_postfix(loss=f"{out.loss.item():.3f}", px=f"{np.mean(window):.2f}")

    loop.run(optimizer, cfg.ground_steps, lambda i: loop.lr_at(cfg, i, cfg.ground_steps), step, after=after,
             desc="stage 1: grounding", show=show)
    return {"ground_steps": cfg.ground_steps, "ground_seconds": round(time.time() - t0, 1),
            "ground_px": round(float(np.mean(window)), 2)}


# ----------------------------------------------------------------------------------------------------
# The interface train.py calls


def check(cfg, targets: dict) -> None:
    """The stages' refusals, before any of them trains, in the order they run: stage 0 and stage 1 learn from the
    target suites' toy states (the plan tokens' labels are checked as they are made, `plan_labels`)."""
    if cfg.vision_steps:
        require_toy(targets, "--vision-steps")
    if cfg.ground_steps:
        require_toy(targets, "--ground-steps")


def before_training(model: mv.MetaVLA, cfg, targets: dict, show: bool) -> tuple[dict, dict | None]:
    """What the tiny model needs before the paper's loop (docs/tiny_run.md), on the target suites `targets`:
    stage 0's tower (trained here, unless --vision-from gave it), frozen with --freeze-vision, then stage 1's
    grounding questions. -> (the stages' figures, stage 0's tower for --out, or None)."""
    stages = {}  # their figures join the summary
    vision_tower = None  # stage 0's tower, written into --out for --vision-from
    if cfg.vision_from:
        stages = {"vision_from": cfg.vision_from}
    elif cfg.vision_steps:
        stages = pretrain_vision(model, targets, cfg, show=show)
        if show:
            print(f"stage 0: {cfg.vision_steps} vision steps in {stages['vision_seconds']:.0f} s; the tower finds the "
                  f"patch of {stages['vision_found']:.0%} of the things shown and places the gripper within "
                  f"{stages['vision_gripper_px']} px, objects within {stages['vision_object_px']} px (mean error per "
                  "axis)", file=sys.stderr)
        vision_tower = {k: v.detach().clone() for k, v in model.towers.state_dict().items()}
    if cfg.freeze_vision:  # from here on (stage 1 and the VLA steps) the tower stays as stage 0 left it
        model.towers.requires_grad_(False)
    if cfg.ground_steps:
        stages.update(pretrain_grounding(model, targets, cfg, show=show))
        if show:
            print(f"stage 1: {cfg.ground_steps} grounding steps in {stages['ground_seconds']:.0f} s; the decoder "
                  f"answers 'where should the gripper go?' within {stages['ground_px']} px (mean error per axis)",
                  file=sys.stderr)
    return stages, vision_tower
