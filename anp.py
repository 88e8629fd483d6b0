"""Attentive Neural Processes and MAR, the Meta-Action-Reasoner of MetaVLA.

What this is: the attention blocks, the deterministic path (self-attention over context pairs, then
cross-attention from the target query) and the stochastic path (self-attention, mean, Gaussian latent)
of an Attentive Neural Process (ANP), assembled twice:
  * `MAR`, the module MetaVLA plugs into its Llama decoder (paper s.3.2.1, eq. (1)-(2)): one context
    set (the context bank) shared by a whole batch of target queries, cached as a `MARMemory`;
  * `ANP` (and its mean-aggregation baseline `NP`), the complete 1-D regression model of Kim et al.,
    trained on Gaussian-process curves by `python anp.py --gp` as a runnable check of the same code.

What it leaves out: the VLA itself (metavla.py fuses m = [r_T ; z] into the LM head), multi-sample
ELBO estimates (one reparameterised z, as in the reference), and the ANP paper's 2-D image experiments.

References: MetaVLA paper s.3.2.1 "Architecture", eq. (1) and (2), appendix "Model Architecture" and
the symbol table; Kim et al. 2019 "Attentive Neural Processes" and DeepMind's
`attentive_neural_process.ipynb` (google-deepmind/neural-processes).

Shape legend: B batch (curves, or VLA samples), N set size, Nc context pairs, Nt target points,
C model width (hidden), nh heads, hs head size C // nh, dz latent size, x_dim / y_dim feature widths.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.distributions import Normal, kl_divergence

SIGMA_FLOOR = 0.1  # ANP reference: sigma = 0.1 + 0.9 * squash(.) for both q(z|s) and p(y|...)
Y_WIDTH = 14  # the widest action in MetaVLA's context bank (bimanual, 2 x 7-DoF): MAR's y_dim, data.py's padding

# ----------------------------------------------------------------------------------------------------
# Leaf pieces: MLP, masked mean, multi-head attention block over sets


class MLP(nn.Sequential):
    """n_layers Linear layers with ReLU between them, none after the last (the reference's batch_mlp)."""

    def __init__(self, d_in, d_hidden, d_out, n_layers):
        dims = [d_in] + [d_hidden] * (n_layers - 1) + [d_out]
        layers = [layer for a, b in zip(dims[:-1], dims[1:]) for layer in (nn.Linear(a, b), nn.ReLU())]
        super().__init__(*layers[:-1])  # Linear, ReLU, ..., Linear: the keys 0, 2, 4, ... of the Linear layers


def masked_mean(h, set_mask):
    """Mean over the set dim of h (B, N, C) using only entries where set_mask (B, N) is True."""
    if set_mask is None:
        return h.mean(1)
    w = set_mask.unsqueeze(-1).to(h.dtype)  # (B, N, 1)
    return (h * w).sum(1) / w.sum(1)  # (B, C)


class AttentionBlock(nn.Module):
    """Multi-head attention from queries (B, Nq, C) into a set (B, Nk, C) with a key-padding mask.

    Paper appendix: "Each attention block is followed by Layer Normalization and a final MLP
    projection". The residual around the attention is our choice (Transformer post-LN, as in
    the common PyTorch ANP ports); self-attention is the call block(h, h, h, mask).
    """

    def __init__(self, dim, n_heads):
        super().__init__()
        if dim % n_heads:
            raise ValueError(f"hidden={dim} must be divisible by n_heads={n_heads}")
        self.n_heads = n_heads
        self.q_proj, self.k_proj, self.v_proj = (nn.Linear(dim, dim) for _ in range(3))
        self.out_proj = nn.Linear(dim, dim)
        self.norm = nn.LayerNorm(dim)
        self.proj = MLP(dim, dim, dim, 2)

    def forward(self, query, key, value, key_mask=None):
        q = self._heads(self.q_proj(query))  # q, then k, v (nn.MultiheadAttention's order): the gradients sum in it
        return self._attention(query, q, *self.project_kv(key, value), key_mask)

    def attend(self, query, k, v, key_mask=None):
        """query (B, Nq, C) into a set whose k, v (B, nh, Nk, hs) are already projected (`project_kv`); key_mask
        (B, Nk) -> (B, Nq, C)."""
        return self._attention(query, self._heads(self.q_proj(query)), k, v, key_mask)

    def _heads(self, x):  # (B, N, C) -> (B, nh, N, hs)
        B, N, C = x.shape
        return x.view(B, N, self.n_heads, C // self.n_heads).transpose(1, 2)

    def project_kv(self, key, value):
        """The set's side of the attention, which a fixed set (MAR's memory) computes once: (B, Nk, C) each ->
        k, v (B, nh, Nk, hs)."""
        return self._heads(self.k_proj(key)), self._heads(self.v_proj(value))

    def _attention(self, query, q, k, v, key_mask):
        B, Nq, C = query.shape
        mask = None if key_mask is None else key_mask[:, None, None, :]  # (B, 1, 1, Nk), True = attend
        # Attention(q, k, v) = softmax(q k^T / sqrt(hs)) v per head, masked keys left out of the softmax
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)  # (B, nh, Nq, hs)
        a = a.transpose(1, 2).reshape(B, Nq, C)  # (B, Nq, C)
        return self.proj(self.norm(query + self.out_proj(a)))  # (B, Nq, C)

    def weights(self, query, k, key_mask=None):
        """The softmax of `attend`, written out: query (B, Nq, C), k (B, nh, Nk, hs) -> (B, nh, Nq, Nk), each
        row summing to 1 over the unmasked keys (for looking at what a query reads)."""
        q = self._heads(self.q_proj(query))  # (B, nh, Nq, hs)
        scores = q @ k.transpose(-1, -2) / q.shape[-1] ** 0.5  # (B, nh, Nq, Nk)
        if key_mask is not None:
            scores = scores.masked_fill(~key_mask[:, None, None, :], float("-inf"))
        return scores.softmax(-1)


# ----------------------------------------------------------------------------------------------------
# The two paths of an (A)NP, batched over B context sets; `attentive=False` gives the NP baseline.
#
#   deterministic:  r_Ci = SelfAttn( MLP([x_Ci ; y_Ci]) )_i              (paper: "self-attention rep.")
#                   r_T  = CrossAttn( q = g(x_T), k = g(x_C), v = r_C )  (g: one MLP shared by k and q)
#   stochastic:     s_Ci = SelfAttn( MLP'([x_Ci ; y_Ci]) )_i,   s̄_C = mean_i s_Ci
#                   q(z | s̄_C) = N(mu(s̄_C), sigma(s̄_C)),     sigma = 0.1 + 0.9 * sigmoid(.)
#   NP baseline:    no attention; r_T = mean_i MLP([x_Ci ; y_Ci]) for every target, s̄_C = mean_i MLP'(.)


class DeterministicPath(nn.Module):
    """Context pairs -> r_C (memory), then target inputs -> r_T."""

    def __init__(self, x_dim, pair_dim, hidden, n_heads, attentive=True):
        super().__init__()
        self.attentive = attentive
        self.pair_mlp = MLP(pair_dim, hidden, hidden, 3)
        if attentive:
            self.self_attn = AttentionBlock(hidden, n_heads)
            self.key_query_mlp = MLP(x_dim, hidden, hidden, 2)  # ANP reference: rep='mlp', shared
            self.cross_attn = AttentionBlock(hidden, n_heads)

    def encode(self, x_C, pairs_C, set_mask=None):
        """-> r_C (B, Nc, C) and the cross-attention keys k_C = g(x_C) (B, Nc, C), None for the NP."""
        r_C = self.pair_mlp(pairs_C)  # (B, Nc, C)
        if not self.attentive:
            return r_C, None
        return self.self_attn(r_C, r_C, r_C, set_mask), self.key_query_mlp(x_C)

    def query(self, x_T, r_C, k_C, set_mask=None):
        """-> r_T (B, Nt, C): what the context says about each target input x_T (B, Nt, x_dim)."""
        if not self.attentive:
            return masked_mean(r_C, set_mask).unsqueeze(1).expand(-1, x_T.shape[1], -1)
        return self.query_projected(x_T, *self.cross_attn.project_kv(k_C, r_C), set_mask)

    def query_projected(self, x_T, k, v, set_mask=None):
        """`query` with the cross-attention's keys and values already projected (AttentionBlock.project_kv)."""
        return self.cross_attn.attend(self.key_query_mlp(x_T), k, v, set_mask)


class LatentPath(nn.Module):
    """A set of pairs -> the Gaussian q(z | s̄); the same module gives the prior and the posterior."""

    def __init__(self, pair_dim, hidden, latent_dim, n_heads, attentive=True):
        super().__init__()
        self.attentive = attentive
        self.pair_mlp = MLP(pair_dim, hidden, hidden, 3)
        if attentive:
            self.self_attn = AttentionBlock(hidden, n_heads)
        self.head = MLP(hidden, hidden, 2 * latent_dim, 2)  # -> (mu, pre-sigma)

    def forward(self, pairs, set_mask=None):
        """pairs (B, N, pair_dim) -> q(z | s̄) as a Normal with batch shape (B, dz)."""
        s = self.pair_mlp(pairs)  # (B, N, C)
        if self.attentive:
            s = self.self_attn(s, s, s, set_mask)  # s_i
        mu, pre_sigma = self.head(masked_mean(s, set_mask)).chunk(2, dim=-1)  # (B, dz) each
        return Normal(mu, SIGMA_FLOOR + (1 - SIGMA_FLOOR) * torch.sigmoid(pre_sigma))


# ----------------------------------------------------------------------------------------------------
# MAR: one context set (the context bank) shared by a batch of target queries
#
#   eq. (1)  p(y_T | x_T, x_C, y_C) := ∫ p(y_T | x_T, r_T, z) q(z | s̄_C) dz
#   eq. (2)  log p(y_T | x_T, x_C, y_C) >= E_{q(z|s̄_T)}[ log p(y_T | x_T, r_T, z) ] - KL( q(z|s̄_T) || q(z|s̄_C) )
#
# MAR returns m = [r_T ; z] (or r_T alone, the paper's default); the VLA's LM head is the decoder
# p(y_T | x_T, r_T, z). The batch is one target set with one z, so eq. (2) has one KL for the whole batch,
# summed over dz; MetaVLA.forward weighs it against the batch's summed log-likelihood (both per target token).
# The paths take a batch of sets (the ANP's curves): MAR gives them one, its context set as C[None] and its B
# queries as the one target set x_T[None].


@dataclass
class MARMemory:
    """Everything that depends only on the context. The VLA caches it at inference, so that a query costs g(x_T),
    one attention over projected keys and values, and the block's output layers. Its leading axis counts the
    context sets: one for MAR (PerPositionMAR: one per decoded position)."""

    k: torch.Tensor | None  # (1, nh, Nc, hs) cross-attention keys: k_proj(g(x_C)), per head; None for the NP
    v: torch.Tensor  # (1, nh, Nc, hs) its values: v_proj(r_C), r_C the self-attended context reps; the NP: its
    # r_T = mean_i r_Ci, (1, 1, C), the same for every target
    set_mask: torch.Tensor | None  # (1, Nc) bool, True = a real context pair; None: every pair is real, and the
    # attention takes no mask (the same numbers, sooner; docs/benchmarks.md)
    prior_mu: torch.Tensor | None = None  # (1, dz) mean of q(z | s̄_C); stochastic path only
    prior_sigma: torch.Tensor | None = None  # (1, dz)


class MAR(nn.Module):
    """Meta-Action-Reasoner. x: a backbone feature (x_dim); y: an action padded to y_dim with a mask.

    The paper's "MAR latent dimension 2048" (7B) is `hidden` here, and `latent_dim` with the
    stochastic path (our reading: the paper's default MAR is deterministic yet lists that width).
    `attentive=False` is the Neural Process in its place (the baseline the ANP paper improves on): no
    attention, r_T = mean_i MLP([x_Ci ; y_Ci]) for every target, so it cannot pick the pairs that matter.
    """

    def __init__(self, x_dim, y_dim=Y_WIDTH, hidden=128, latent_dim=128, n_heads=8, stochastic=False,
                 attentive=True):
        super().__init__()
        self.x_dim, self.y_dim, self.stochastic, self.attentive = x_dim, y_dim, stochastic, attentive
        pair_dim = x_dim + 2 * y_dim  # [x ; y * y_mask ; y_mask]
        self.deterministic = DeterministicPath(x_dim, pair_dim, hidden, n_heads, attentive)
        self.latent = LatentPath(pair_dim, hidden, latent_dim, n_heads, attentive) if stochastic else None
        self.out_dim = hidden + latent_dim if stochastic else hidden  # m = [r_T ; z] or r_T

    def _pairs(self, x, y, y_mask):
        """x (..., N, x_dim), y (N, y_dim), y_mask (N, y_dim) bool -> [x ; y * y_mask ; y_mask] (..., N, pair_dim).

        Our choice for mixing 7-DoF and 14-DoF actions in one memory: y is embedded as
        [y * y_mask ; y_mask], so a padded dim is told apart from a real zero and its value is unused.
        """
        N = x.shape[-2]
        if x.shape[-1] != self.x_dim or y.shape != (N, self.y_dim):
            raise ValueError(f"MAR expects x ({N}, {self.x_dim}) and y ({N}, {self.y_dim}), "
                             f"got x {tuple(x.shape[-2:])}, y {tuple(y.shape)}")
        if y_mask is None:
            y_mask = torch.ones_like(y, dtype=torch.bool)
        if y_mask.shape != y.shape or y_mask.dtype != torch.bool:
            raise ValueError(f"y_mask must be bool {tuple(y.shape)}, got {y_mask.dtype} {tuple(y_mask.shape)}")
        y = torch.where(y_mask, y, 0)  # where, not *, so NaN/garbage in padded dims cannot leak
        y_part = torch.cat([y, y_mask.to(x.dtype)], dim=-1).expand(*x.shape[:-1], -1)  # (..., N, 2 y_dim)
        return torch.cat([x, y_part], dim=-1)  # (..., N, pair_dim)

    def encode_context(self, x_C, y_C, y_mask, set_mask=None):
        """x_C (Nc, x_dim), y_C (Nc, y_dim), y_mask (Nc, y_dim) bool, set_mask (Nc,) bool -> MARMemory.

        Runs with autograd as called, so MAR's weights learn through the context encoding.
        """
        if x_C.dim() != 2:
            raise ValueError(f"MAR expects x_C (Nc, {self.x_dim}), got {tuple(x_C.shape)}")
        if set_mask is None:
            set_mask = torch.ones(len(x_C), dtype=torch.bool, device=x_C.device)
        return self._memory(x_C[None], y_C, y_mask, set_mask[None])  # one context set

    def _memory(self, x_C, y_C, y_mask, set_mask):
        """S context sets of the same pairs' actions: x_C (S, Nc, x_dim), set_mask (S, Nc) -> MARMemory."""
        S, Nc = x_C.shape[:2]
        if set_mask.shape != (S, Nc) or set_mask.dtype != torch.bool or not set_mask.any(1).all():
            raise ValueError(f"set_mask must be bool ({Nc},) with at least one True per set, "
                             f"got {set_mask.dtype} {tuple(set_mask.shape)}, {set_mask.sum(-1).tolist()} True")
        # Zero padded entries (where, not *): masked attention and mean then ignore them, and nothing
        # non-finite in a padded row can reach a real one through 0 * NaN.
        x_C = torch.where(set_mask[..., None], x_C, 0)
        pairs_C = torch.where(set_mask[..., None], self._pairs(x_C, y_C, y_mask), 0)  # (S, Nc, pair_dim)
        r_C, k_C = self.deterministic.encode(x_C, pairs_C, set_mask)  # (S, Nc, C) each
        if self.attentive:
            # (S, nh, Nc, hs) each, laid out contiguously: every query reads them whole (the same numbers as views)
            k, v = (t.contiguous() for t in self.deterministic.cross_attn.project_kv(k_C, r_C))
        else:  # the NP: one r_T per set, whatever the query
            k, v = None, masked_mean(r_C, set_mask)[:, None]  # v (S, 1, C)
        key_mask = None if bool(set_mask.all()) else set_mask
        if self.latent is None:
            return MARMemory(k, v, key_mask)
        prior = self.latent(pairs_C, set_mask)  # q(z | s̄_C)
        return MARMemory(k, v, key_mask, prior.mean, prior.stddev)

    def forward(self, x_T, memory, y_T=None, y_T_mask=None):
        """x_T (B, x_dim), B target queries reading one context set -> (m (B, out_dim), kl scalar or None).

        Training with the stochastic path and y_T given: the posterior q(z | s̄_T) from the batch's own (x_T,
        y_T) pairs, one z shared by the batch (one context set, one prior; the paper's s̄_T is a mean over all
        target reps), and kl = KL(q(z|s̄_T) || q(z|s̄_C)) summed over dz. The ANP's targets include its contexts;
        here the batch and the context bank are disjoint, so s̄_T uses the batch. Otherwise (eval, or no y_T)
        z = prior mean and kl = None.
        """
        if x_T.dim() != 2 or x_T.shape[1] != self.x_dim or memory.v.shape[0] != 1:
            raise ValueError(f"MAR expects x_T (B, {self.x_dim}) and a memory of one context set, got x_T "
                             f"{tuple(x_T.shape)} and {memory.v.shape[0]} sets")
        B = x_T.shape[0]
        x_T = x_T[None]  # (1, B, x_dim): the batch's queries, one target set
        if memory.k is None:  # the NP's mean, the same for every query
            r_T = memory.v.expand(-1, B, -1)  # (1, B, C)
        else:
            r_T = self.deterministic.query_projected(x_T, memory.k, memory.v, memory.set_mask)  # (1, B, C)
        if self.latent is None:
            return r_T[0], None  # m = r_T
        if self.training and y_T is not None:
            posterior = self.latent(self._pairs(x_T, y_T, y_T_mask))  # q(z | s̄_T), batch shape (1, dz)
            z = posterior.rsample()  # (1, dz), reparameterised
            kl = kl_divergence(posterior, Normal(memory.prior_mu, memory.prior_sigma)).sum()
        else:
            z, kl = memory.prior_mu, None  # never the target-informed posterior at eval (label leak)
        m = torch.cat([r_T, z[:, None].expand(-1, B, -1)], dim=-1)  # m = [r_T ; z]  (1, B, C + dz)
        return m[0], kl

    @torch.no_grad()
    def attention(self, x_T, memory):
        """What each query reads: the cross-attention's weights over the context pairs, averaged over heads.
        x_T (B, x_dim) -> (B, Nc)."""
        if memory.k is None:
            raise ValueError("MAR.attention: an NP (attentive=False) has no attention to look at")
        queries = self.deterministic.key_query_mlp(x_T[None])  # (1, B, C), as in `forward`
        return self.deterministic.cross_attn.weights(queries, memory.k, memory.set_mask).mean(1)[0]  # (B, Nc)


class PerPositionMAR(MAR):
    """MAR read at each of S decoded positions (MetaVLA's "per-position" reading, docs/design.md, "MAR's reading"):
    S context sets that share the pairs' actions y_C, set j pairing each context frame's hidden state at its j-th
    decoded position with its action, and the target's query at position j reading set j only. Each set is an ANP
    of its own (its memory, its latent, its KL, the KLs summed); the weights are MAR's, one module for all sets."""

    def encode_context(self, x_C, y_C, y_mask, set_mask=None):
        """x_C (S, Nc, x_dim), y_C (Nc, y_dim), y_mask (Nc, y_dim) bool, set_mask (S, Nc) bool -> MARMemory of S
        sets."""
        if x_C.dim() != 3:
            raise ValueError(f"PerPositionMAR expects x_C (S, Nc, {self.x_dim}), got {tuple(x_C.shape)}")
        if set_mask is None:
            set_mask = torch.ones(x_C.shape[:2], dtype=torch.bool, device=x_C.device)
        return self._memory(x_C, y_C, y_mask, set_mask)

    def forward(self, x_T, memory, y_T=None, y_T_mask=None):
        """x_T (B, S, x_dim), query j reading set j -> (m (B, S, out_dim), kl summed over the sets or None)."""
        S = memory.v.shape[0]
        if x_T.dim() != 3 or x_T.shape[1:] != (S, self.x_dim):
            raise ValueError(f"PerPositionMAR expects x_T (B, {S}, {self.x_dim}) for {S} context sets, got "
                             f"{tuple(x_T.shape)}")
        B = x_T.shape[0]
        x_T = x_T.transpose(0, 1)  # (S, B, x_dim): set j's queries
        if memory.k is None:  # the NP's mean, the same for every query of a set
            r_T = memory.v.expand(-1, B, -1)  # (S, B, C)
        else:
            r_T = self.deterministic.query_projected(x_T, memory.k, memory.v, memory.set_mask)  # (S, B, C)
        if self.latent is None:
            return r_T.transpose(0, 1), None
        if self.training and y_T is not None:
            posterior = self.latent(self._pairs(x_T, y_T, y_T_mask))  # q(z | s̄_T) per set, batch shape (S, dz)
            z = posterior.rsample()  # (S, dz)
            kl = kl_divergence(posterior, Normal(memory.prior_mu, memory.prior_sigma)).sum()  # the sets' KLs summed
        else:
            z, kl = memory.prior_mu, None
        m = torch.cat([r_T, z[:, None].expand(-1, B, -1)], dim=-1)  # (S, B, C + dz)
        return m.transpose(0, 1), kl

    def at_position(self, x_T, memory, j: int):
        """Decoded position j alone, as predict_action reads it one token at a time: x_T (B, x_dim) reading set j,
        as MAR reads its one set -> m (B, out_dim) (eval: z is the prior's mean)."""
        pick = slice(j, j + 1)
        one = MARMemory(*(None if t is None else t[pick] for t in (memory.k, memory.v, memory.set_mask,
                                                                    memory.prior_mu, memory.prior_sigma)))
        return MAR.forward(self, x_T, one)[0]

    @torch.no_grad()
    def attention(self, x_T, memory):
        """MAR.attention at each position: x_T (B, S, x_dim) -> (B, S, Nc)."""
        if memory.k is None:
            raise ValueError("MAR.attention: an NP (attentive=False) has no attention to look at")
        queries = self.deterministic.key_query_mlp(x_T.transpose(0, 1))  # (S, B, C)
        return self.deterministic.cross_attn.weights(queries, memory.k, memory.set_mask).mean(1).transpose(0, 1)


# ----------------------------------------------------------------------------------------------------
# ANP for 1-D regression (Kim et al. 2019, s.3): batched contexts, decoder, ELBO loss


class ANP(nn.Module):
    """Both paths plus the decoder concat(r_T, z, x_T) -> MLP -> (mu, sigma = 0.1 + 0.9 softplus)."""

    def __init__(self, x_dim=1, y_dim=1, hidden=128, latent_dim=128, n_heads=8, attentive=True):
        super().__init__()
        self.deterministic = DeterministicPath(x_dim, x_dim + y_dim, hidden, n_heads, attentive)
        self.latent = LatentPath(x_dim + y_dim, hidden, latent_dim, n_heads, attentive)
        self.decoder = MLP(hidden + latent_dim + x_dim, hidden, 2 * y_dim, 3)

    def forward(self, x_C, y_C, x_T, y_T=None):
        """x_C (B, Nc, x_dim), y_C (B, Nc, y_dim), x_T (B, Nt, x_dim), y_T (B, Nt, y_dim) or None.

        -> (p(y_T | x_T, r_T, z) as a Normal (B, Nt, y_dim), KL per curve (B,) or None).
        Training with y_T: z ~ q(z | s̄_T), the targets including the contexts; else z = prior mean.
        """
        pairs_C = torch.cat([x_C, y_C], -1)  # (B, Nc, x_dim + y_dim)
        r_C, k_C = self.deterministic.encode(x_C, pairs_C)
        r_T = self.deterministic.query(x_T, r_C, k_C)  # (B, Nt, C)
        prior = self.latent(pairs_C)  # q(z | s̄_C), (B, dz)
        if self.training and y_T is not None:
            posterior = self.latent(torch.cat([x_T, y_T], -1))  # q(z | s̄_T)
            z, kl = posterior.rsample(), kl_divergence(posterior, prior).sum(-1)  # (B, dz), (B,)
        else:
            z, kl = prior.mean, None
        z = z.unsqueeze(1).expand(-1, x_T.shape[1], -1)  # tiled per target (B, Nt, dz)
        mu, pre_sigma = self.decoder(torch.cat([r_T, z, x_T], -1)).chunk(2, dim=-1)
        return Normal(mu, SIGMA_FLOOR + (1 - SIGMA_FLOOR) * F.softplus(pre_sigma)), kl


def NP(**kwargs):
    """The Neural Process baseline: the same model with mean aggregation instead of attention."""
    return ANP(attentive=False, **kwargs)


# Negative eq. (2) per target point, the convention of the ANP notebook's `LatentModel`, z ~ q(z | s̄_T) sampled once:
#   loss = mean_{b, t} -log N(y_bt | mu(r_bt, z_b, x_bt), sigma(.)) + mean_b KL(q(z|s̄_T,b) || q(z|s̄_C,b)) / Nt
# With sigma >= 0.1 the NLL per point cannot go below 0.5 log(2 pi) + log(0.1) = -1.3836.


def elbo_loss(p_y, y_T, kl):
    """p_y (B, Nt, y_dim) Normal, y_T (B, Nt, y_dim), kl (B,) summed over dz -> scalar loss."""
    return -p_y.log_prob(y_T).mean() + (kl / y_T.shape[1]).mean()


# ----------------------------------------------------------------------------------------------------
# 1-D Gaussian-process data (the ANP notebook's GPCurvesReader)

GP = dict(lengthscale=(0.1, 0.6), signal=(0.1, 1.0), noise=0.02, x_range=(-2.0, 2.0),
          context=(3, 49), extra_targets=(2, 50), batch=16)


def gp_curves(x, generator):
    """y ~ GP(0, k) at x (B, N, 1), k = s^2 exp(-(x - x')^2 / (2 l^2)) + noise^2 I, per-curve l and s."""
    B = x.shape[0]
    lo, hi = GP["lengthscale"]
    l = lo + (hi - lo) * torch.rand(B, 1, 1, generator=generator, dtype=torch.float64)
    lo, hi = GP["signal"]
    s = lo + (hi - lo) * torch.rand(B, 1, 1, generator=generator, dtype=torch.float64)
    x64 = x.to(torch.float64)
    k = s**2 * torch.exp(-0.5 * ((x64 - x64.transpose(1, 2)) / l) ** 2)  # (B, N, N)
    k = k + GP["noise"] ** 2 * torch.eye(x.shape[1], dtype=torch.float64)  # float64: Cholesky-safe
    eps = torch.randn(B, x.shape[1], 1, generator=generator, dtype=torch.float64)
    return (torch.linalg.cholesky(k) @ eps).to(x.dtype)  # (B, N, 1)


def gp_batch(generator, batch_size=GP["batch"]):
    """-> x_C, y_C (B, Nc, 1), x_T, y_T (B, Nt, 1); the targets are the Nc contexts first, then extras."""
    Nc = int(torch.randint(GP["context"][0], GP["context"][1] + 1, (), generator=generator))
    Nt = Nc + int(torch.randint(GP["extra_targets"][0], GP["extra_targets"][1] + 1, (), generator=generator))
    lo, hi = GP["x_range"]
    x_T = lo + (hi - lo) * torch.rand(batch_size, Nt, 1, generator=generator)
    y_T = gp_curves(x_T, generator)
    return x_T[:, :Nc], y_T[:, :Nc], x_T, y_T


def train_gp(model, steps, lr, generator, desc):
    """Adam with cosine decay on fresh GP batches; one reparameterised z per step."""
    from tqdm import tqdm

    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    model.train()
    bar = tqdm(range(steps), desc=desc, mininterval=1.0)
    for _ in bar:
        x_C, y_C, x_T, y_T = gp_batch(generator)
        p_y, kl = model(x_C, y_C, x_T, y_T)
        loss = elbo_loss(p_y, y_T, kl)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        bar.set_postfix(loss=f"{loss.item():.3f}", refresh=False)


@torch.no_grad()
def evaluate_gp(model, batches):
    """Per-point NLL with z = prior mean (eval mode): on the context points, and on the held-out
    targets (the extra points, not in the context)."""
    model.eval()
    ctx, tgt = [], []
    for x_C, y_C, x_T, y_T in batches:
        nll = -model(x_C, y_C, x_T)[0].log_prob(y_T)  # (B, Nt, 1)
        ctx.append(nll[:, : x_C.shape[1]].flatten())
        tgt.append(nll[:, x_C.shape[1]:].flatten())
    return {"context_nll": torch.cat(ctx).mean().item(), "target_nll": torch.cat(tgt).mean().item()}


def plot_gp(models, path, generator, n_curves=3, n_context=10):
    """ANP paper fig. 1 style: truth, contexts, mean and +-2 sigma; one column per model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = torch.linspace(*GP["x_range"], 200).expand(n_curves, -1).unsqueeze(-1)  # (n, 200, 1)
    y = gp_curves(x, generator)
    idx = torch.randperm(200, generator=generator)[:n_context]
    fig, axes = plt.subplots(n_curves, len(models), figsize=(5 * len(models), 2.6 * n_curves),
                             sharex=True, squeeze=False)
    for col, (name, model) in enumerate(models.items()):
        model.eval()
        with torch.no_grad():
            p_y = model(x[:, idx], y[:, idx], x)[0]
        for row in range(n_curves):
            ax, mu, sd = axes[row, col], p_y.mean[row, :, 0], p_y.stddev[row, :, 0]
            ax.plot(x[row, :, 0], y[row, :, 0], "k:", lw=1.5, label="ground truth")
            ax.plot(x[row, :, 0], mu, "b", lw=2, label="predicted mean")
            ax.fill_between(x[row, :, 0], mu - 2 * sd, mu + 2 * sd, color="tab:blue", alpha=0.2, label="±2σ")
            ax.plot(x[row, idx, 0], y[row, idx, 0], "ko", ms=5, label="context")
            if row == 0:
                ax.set_title(name)
    axes[0, -1].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------------
# Command line: python anp.py --gp [--steps N] [--seed S] [--out PNG|DIR] [--json]

FIGURE = "anp_gp.png"  # the figure's name when --out is a directory


class OneLineParser(argparse.ArgumentParser):
    """argparse with its errors in one line and no usage block, as train.py's and evaluate.py's."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see python {self.prog} --help)\n")


def figure_path(parser, out: str) -> Path:
    """--out: a .png file (its directory made if missing), or an existing directory, which gets FIGURE.
    matplotlib would add .png to any other name, and write somewhere the printed path does not say."""
    path = Path(out)
    if path.is_dir():
        return path / FIGURE
    if path.suffix.lower() != ".png":
        parser.error(f"--out {out}: expected a .png file or an existing directory (which gets {FIGURE})")
    blocking = next((p for p in path.parents if p.exists() and not p.is_dir()), None)
    if blocking is not None:
        parser.error(f"--out {out}: {blocking} is a file, not a directory")
    return path


def main(argv=None):
    parser = OneLineParser(prog="anp.py", description="Train an NP and an ANP on 1-D GP curves and compare them.")
    parser.add_argument("--gp", action="store_true", help="run the GP regression demo")
    parser.add_argument("--steps", type=int, default=3000, help="training steps per model")
    parser.add_argument("--lr", type=float, default=1e-3, help="Adam learning rate (cosine decay)")
    parser.add_argument("--seed", type=int, default=0, help="weight init and training curves")
    parser.add_argument("--out", default=f"docs/{FIGURE}",
                        help=f"the figure: a .png file, or an existing directory that gets {FIGURE}")
    parser.add_argument("--json", action="store_true", help="print a JSON summary as the last line")
    args = parser.parse_args(argv)
    if not args.gp:
        parser.error("nothing to do: pass --gp")
    if args.steps < 1:
        parser.error(f"--steps must be at least 1, got {args.steps}")
    if not (math.isfinite(args.lr) and args.lr > 0):  # nan passes `lr <= 0`; Adam takes inf and yields NaN weights
        parser.error(f"--lr must be a positive number, got {args.lr}")
    figure = figure_path(parser, args.out)
    t0 = time.time()
    # One thread: these matmuls are small, and on a busy machine two threads that wait for each other make a
    # step many times slower (docs/benchmarks.md).
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)  # weight init
    models = {"NP": NP(), "ANP": ANP()}
    for name, model in models.items():  # both models see the same training curves
        train_gp(model, args.steps, args.lr, torch.Generator().manual_seed(args.seed), name)
    eval_gen = torch.Generator().manual_seed(1234)  # the same held-out curves for every run and model
    held_out = [gp_batch(eval_gen) for _ in range(16)]
    results = {name: evaluate_gp(model, held_out) for name, model in models.items()}
    figure.parent.mkdir(parents=True, exist_ok=True)
    plot_gp(models, figure, torch.Generator().manual_seed(5678))
    seconds = time.time() - t0
    print(f"\n{'model':<6} {'context NLL/point':>18} {'target NLL/point':>17}")
    for name, r in results.items():
        print(f"{name:<6} {r['context_nll']:>18.3f} {r['target_nll']:>17.3f}")
    print(f"{args.steps} steps per model, {seconds:.0f} s; figure: {figure}")
    if args.json:
        summary = {"np": results["NP"], "anp": results["ANP"], "steps": args.steps, "seconds": round(seconds, 1)}
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
