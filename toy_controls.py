"""toy_controls.py: two toy worlds where only the context can tell the right action (positive controls for MAR).

In the toy suites the frame and the instruction decide the action, so a context of other demonstrations has
nothing to add, and MetaVLA's context measures inert there (docs/table1.md). These two variants of `toy_goal`
(fixed layout, solved by the tiny run) leave one fact open that only the window's demonstrations show:

  * `hidden-embodiment`: one fact shared by the whole context. Every window (the K steps between two context
    refreshes) draws a transform c of the action space, a sign flip of dx, dy or both, as if the arm's axes
    had been remounted. c applies to every demonstration action of the window (the context pairs and the
    training targets alike) and, at evaluation, the environment applies c to the policy's actions. A policy
    without context can only average over c. The flips keep every action inside its bounds, are their own
    inverses, and make the two axes independent facts; `flip-xy` is held out of training altogether (the
    two flips seen only one at a time), to ask whether MAR adapts to an embodiment it never trained on.
  * `hidden-goal`: one fact per task. The ten goal tasks are grouped by the object they move (the black bowl
    goes to the plate or the stove, ...); every window redraws each object's destination, the instruction
    reads "put the black bowl where the demonstrations put it", and the object's own demonstrations in the
    memory show the goal. The demos are toy_goal's (cached in toy_data/ as for the tiny run); a window takes
    each object's current task for both its targets and its context.

What stays the tiny run's: the tower (stage 0 on all four suites), the demos, the loop, the plan tokens. The
targets are the world's `toy_goal` alone; the context bank holds its context split plus the other three suites'
(b_C frames each), as in the tiny run. With `hidden-goal` the goal suite's b_C frames are split evenly over its
objects, so each object's demonstrations are in every memory, b_C / 4 times among 4 b_C pairs.

A fact is named on the command line: a transform (`flip-x`) or, for `hidden-goal`, one destination index per
object (`0,2,1,0`; GOAL_OBJECTS gives the order and GOAL_CHOICES the destinations).

References: MetaVLA paper s.3.2.2-3.2.3 (the banks, the refresh every K steps) and s.1 ("selective attention to
relevant demonstrations"); docs/table1.md, "When the context matters" (the tables these worlds make).
"""
from __future__ import annotations

import copy
import dataclasses

import numpy as np

import data
import toy_world

WORLDS = ("toy", "hidden-embodiment", "hidden-goal")  # "toy": the toy suites as they are
SUITE = "toy_goal"  # the suite both worlds vary: one fixed layout, solved when the goal is known
FACT_STREAM = 1  # a window's fact draws from rng(seed, window, FACT_STREAM): apart from the frames' draws

# hidden-embodiment: signs applied to (dx, dy), LIBERO's first two action dims (toy_world.ACTION_DIM's layout)
TRANSFORMS = {"identity": (1.0, 1.0), "flip-x": (-1.0, 1.0), "flip-y": (1.0, -1.0), "flip-xy": (-1.0, -1.0)}
TRAIN_TRANSFORMS = ("identity", "flip-x", "flip-y")
HELD_OUT = "flip-xy"
MOVE_DIMS = slice(0, 2)

# hidden-goal: the goal suite's tasks grouped by the object they move, in toy_world.GOAL_PAIRS's order
GOAL_OBJECTS = tuple(dict.fromkeys(a for a, _, _ in toy_world.GOAL_PAIRS))
GOAL_CHOICES = {o: tuple(i for i, (a, _, _) in enumerate(toy_world.GOAL_PAIRS) if a == o) for o in GOAL_OBJECTS}
GOAL_INSTRUCTION = "put the {} where the demonstrations put it"
# Evaluation facts: destination k mod n of every object, k = 0 .. 11 (12 = lcm of the objects' 1, 2, 3, 4
# choices), so that each object meets each of its destinations equally often.
GOAL_EVAL_FACTS = tuple(",".join(str(k % len(GOAL_CHOICES[o])) for o in GOAL_OBJECTS) for k in range(12))


class ControlError(ValueError):
    """Bad input: a world or fact that does not exist."""


def check_world(world: str) -> str:
    if world not in WORLDS:
        raise ControlError(f"--world {world!r}: expected one of {', '.join(WORLDS)}")
    return world


# ----------------------------------------------------------------------------------------------------
# Facts: what one window holds fixed, drawn per window or named on the command line


def parse_fact(world: str, text: str):
    """A fact's name -> the fact: hidden-embodiment, the transform's name; hidden-goal, the tuple of each object's
    destination index (into GOAL_CHOICES)."""
    if world == "hidden-embodiment":
        if text not in TRANSFORMS:
            raise ControlError(f"--fact {text!r}: hidden-embodiment's facts are {', '.join(TRANSFORMS)}")
        return text
    if world == "hidden-goal":
        parts = text.split(",")
        n = [len(GOAL_CHOICES[o]) for o in GOAL_OBJECTS]
        if len(parts) != len(n) or not all(p.isdigit() and int(p) < k for p, k in zip(parts, n)):
            raise ControlError(f"--fact {text!r}: hidden-goal's facts are {len(n)} destination indices, one per object "
                               f"({', '.join(f'{o}: 0-{k - 1}' for o, k in zip(GOAL_OBJECTS, n))}), e.g. 0,2,1,0")
        return tuple(int(p) for p in parts)
    raise ControlError(f"--fact {text!r}: the toy world has no facts (give --world)")


def fact_name(world: str, fact) -> str:
    return fact if world == "hidden-embodiment" else ",".join(map(str, fact))


def window_fact(world: str, seed: int, window: int):
    """The fact of training window `window`: a training transform, or each object's destination, uniformly."""
    rng = np.random.default_rng([seed, window, FACT_STREAM])
    if world == "hidden-embodiment":
        return TRAIN_TRANSFORMS[rng.integers(len(TRAIN_TRANSFORMS))]
    return tuple(int(rng.integers(len(GOAL_CHOICES[o]))) for o in GOAL_OBJECTS)


def eval_facts(world: str) -> list[str]:
    """The facts a closing evaluation runs, each with its own memory: every training transform, or GOAL_EVAL_FACTS."""
    return list(TRAIN_TRANSFORMS) if world == "hidden-embodiment" else list(GOAL_EVAL_FACTS)


def other_fact(world: str, name: str) -> str:
    """A mismatched memory's fact: the next training transform; or every object's next destination (an object
    with one destination keeps it)."""
    if world == "hidden-embodiment":
        order = TRAIN_TRANSFORMS if name in TRAIN_TRANSFORMS else (HELD_OUT, *TRAIN_TRANSFORMS)
        return order[(order.index(name) + 1) % len(order)]
    fact = parse_fact(world, name)
    return fact_name(world, tuple((g + 1) % len(GOAL_CHOICES[o]) for o, g in zip(GOAL_OBJECTS, fact)))


def goal_task(fact: tuple, k: int) -> int:
    """hidden-goal's task k (object GOAL_OBJECTS[k]) under `fact` -> the toy_goal task it is."""
    return GOAL_CHOICES[GOAL_OBJECTS[k]][fact[k]]


def transform(actions: np.ndarray, name: str) -> np.ndarray:  # (..., A) -> (..., A): c applied to dx, dy
    out = np.array(actions, copy=True)
    out[..., MOVE_DIMS] *= np.asarray(TRANSFORMS[name], dtype=out.dtype)
    return out


# ----------------------------------------------------------------------------------------------------
# The data: the world's view of the toy suites


def world_suites(world: str, suites: dict) -> dict:
    """The suites as the world's demonstrations show them.

    hidden-embodiment: every suite's statistics over its actions under all four transforms, so that q01 = -q99
    on dx, dy: normalising then commutes with a flip, and a flipped action is never clipped. hidden-goal: the goal
    suite's episodes read GOAL_INSTRUCTION for their object (the tokenizer, the plans and the banks all see it)."""
    check_world(world)
    if world == "toy":
        return suites
    if SUITE not in suites:
        raise ControlError(f"--world {world}: the data has no {SUITE} suite (have {', '.join(suites)})")
    out = dict(suites)
    if world == "hidden-embodiment":
        for name, ds in suites.items():
            ds = copy.copy(ds)
            flipped = np.concatenate([transform(ds.actions, t) for t in TRANSFORMS])
            ds._statistics = data.compute_statistics(flipped, len(ds.episodes))  # the cache statistics() returns
            out[name] = ds
        return out
    object_of = {toy_world.SUITES[SUITE][i].name: o for o in GOAL_OBJECTS for i in GOAL_CHOICES[o]}
    ds = copy.copy(suites[SUITE])
    ds.episodes = [dataclasses.replace(e, instruction=GOAL_INSTRUCTION.format(object_of[e.task])) for e in ds.episodes]
    out[SUITE] = ds
    return out


class WorldTargetBank:
    """The world's training targets: batches of the goal suite's target frames under the window's fact; window
    w = batches // K, the window the context bank's draw w opened (draw w comes at step w K).

    hidden-embodiment: frames drawn as the TargetBank draws them (every frame alike), c applied to their
    normalised dx, dy. hidden-goal: each sample an object alike, then a frame of its current task."""

    def __init__(self, world: str, view, batch_size: int, K: int, seed: int, rank: int = 0, world_size: int = 1):
        self.world, self.view, self.batch_size, self.K, self.seed, self.rank = world, view, batch_size, K, seed, rank
        self.frames = data.TargetBank([view], batch_size, seed, rank, world_size)  # hidden-embodiment's sampler
        self.by_task = data.task_positions(view)  # {task name: positions in the view}
        self.batches = 0
        self.fact = None  # set: every batch under this fact instead (for looking at a trained model)

    def next_batch(self) -> data.Batch:
        fact = self.fact if self.fact is not None else window_fact(self.world, self.seed, self.batches // self.K)
        self.batches += 1
        if self.world == "hidden-embodiment":
            batch = self.frames.next_batch()
            batch.actions = transform(batch.actions, fact)
            return batch
        rng = np.random.default_rng([self.seed, self.batches - 1, self.rank])
        tasks = toy_world.SUITES[SUITE]
        picks = []
        for k in rng.integers(len(GOAL_OBJECTS), size=self.batch_size):
            positions = self.by_task[tasks[goal_task(fact, k)].name]
            picks.append(positions[rng.integers(len(positions))])
        return data.make_batch([(self.view, np.array(picks))], self.view.action_dim)

    def state_dict(self) -> dict:
        return {"batches": self.batches, "frames": self.frames.state_dict(), "seed": self.seed, "world": self.world}

    def load_state_dict(self, state: dict) -> None:
        if (state.get("seed"), state.get("world")) != (self.seed, self.world):
            theirs = (state.get("seed"), state.get("world"))
            raise data.DataError(f"target bank state for seed, world {theirs}, this bank "
                                 f"has {self.seed, self.world}")
        self.batches = state["batches"]
        self.frames.load_state_dict(state["frames"])


class WorldContextBank(data.ContextBank):
    """The ContextBank (b_C frames from each context task at every refresh) with each draw under its window's
    fact: hidden-embodiment flips every drawn action; hidden-goal draws the goal suite's b_C frames evenly from
    its objects' current tasks. `fact` set: every draw under that fact instead (evaluation's memory)."""

    def __init__(self, world: str, datasets: dict, b_C: int, K: int, seed: int):
        super().__init__(datasets, b_C, K, seed)
        self.world, self.fact = world, None
        goal = datasets[SUITE]
        self.goal_tasks = data.task_positions(goal)
        if world == "hidden-goal" and b_C % len(GOAL_OBJECTS):
            raise data.DataError(f"--b-C {b_C}: hidden-goal splits the goal suite's b_C frames evenly over its "
                                 f"{len(GOAL_OBJECTS)} objects; give a multiple of {len(GOAL_OBJECTS)}")

    def draw(self) -> data.Batch:
        fact = self.fact if self.fact is not None else window_fact(self.world, self.seed, self.draws)
        if self.world == "hidden-embodiment":
            batch = super().draw()
            batch.actions = transform(batch.actions, fact)
            return batch
        rng = np.random.default_rng([self.seed, self.draws])
        self.draws += 1
        tasks = toy_world.SUITES[SUITE]
        parts = []
        for name, ds in self.datasets.items():
            if name != SUITE:
                parts.append((ds, rng.choice(len(ds), size=self.b_C, replace=len(ds) < self.b_C)))
                continue
            each = self.b_C // len(GOAL_OBJECTS)
            picks = [rng.choice(pos, size=each, replace=len(pos) < each)
                     for pos in (self.goal_tasks[tasks[goal_task(fact, k)].name] for k in range(len(GOAL_OBJECTS)))]
            parts.append((ds, np.concatenate(picks)))
        return data.make_batch(parts, self.y_width)


def make_banks(world: str, cfg, suites: dict, aux: dict, rank: int, world_size: int):
    """The world's banks: the goal suite's target split as the only targets; for MetaVLA the context bank of every
    suite's context split (the goal suite's first) and the auxiliary tasks, as run_data.make_banks splits them."""
    splits = {name: data.split_demos(ds, cfg.context_fraction, cfg.seed) for name, ds in suites.items()}
    targets = WorldTargetBank(world, splits[SUITE][0], cfg.batch_size, cfg.K, cfg.seed, rank, world_size)
    if not cfg.uses_mar:
        return targets, None
    contexts = {SUITE: splits[SUITE][1]} | {n: s[1] for n, s in splits.items() if n != SUITE} | aux
    return targets, WorldContextBank(world, contexts, cfg.b_C, cfg.K, cfg.seed)


# ----------------------------------------------------------------------------------------------------
# Evaluation: the world's benchmark (LIBERO's API, as toy_world.ToyBenchmark) and its environments


class TransformedEnv(toy_world.ToyEnv):
    """hidden-embodiment's environment: the policy's action goes through c before the world moves."""

    def __init__(self, task, transform_name: str):
        super().__init__(task)
        self.transform_name = transform_name

    def step(self, action):
        return super().step(transform(np.asarray(action, dtype=np.float64), self.transform_name))


class WorldBenchmark(toy_world.ToyBenchmark):
    """The goal suite under one fact: hidden-embodiment, its ten tasks with c applied to every action;
    hidden-goal, one task per object, the object's destination the fact's, its instruction GOAL_INSTRUCTION."""

    def __init__(self, world: str, fact_text: str):
        super().__init__(SUITE)
        self.world, self.fact = world, parse_fact(world, fact_text)
        if world == "hidden-goal":
            goal = toy_world.SUITES[SUITE]
            self.sources = [goal_task(self.fact, k) for k in range(len(GOAL_OBJECTS))]
            self.tasks = tuple(dataclasses.replace(goal[i], index=k, language=GOAL_INSTRUCTION.format(o))
                               for k, (i, o) in enumerate(zip(self.sources, GOAL_OBJECTS)))

    def get_task_init_states(self, i: int) -> np.ndarray:  # -> (50, S): the source task's, as its demos started
        if self.world == "hidden-goal":
            return toy_world.ToyBenchmark(SUITE).get_task_init_states(self.sources[i])
        return super().get_task_init_states(i)

    def make_env(self, i: int, image_size: int = toy_world.TOY_IMAGE_SIZE):
        if self.world == "hidden-embodiment":
            return TransformedEnv(self.tasks[i], self.fact)
        return toy_world.ToyEnv(self.tasks[i], image_size)
