"""Template-DQN network (after Hausknecht et al., AAAI 2020; our own code).

A text encoder turns an observation into a vector; then one Q head scores verb templates and one
head per object slot scores the slot's filler. A grounded action ``<verb, arg0, arg1>`` is scored
additively::

    Q(o, a) = q_verb(o)[verb] + q_arg0(o)[verb, arg0] + q_arg1(o)[verb, arg1]   # arg slot 0 = "none"

Two departures from microsoft/tdqn, both measured to matter here: the object heads are conditioned
on the template (one block of scores per verb, as template-conditioned object decoders do), since
with verb-independent object heads "walk to wineglass" and "grab wineglass" can only differ by a
state-wide verb offset; and the three heads are fitted jointly through their sum (tdqn regresses each
head on the TD target separately), so the valid-action argmax uses one number per action.

Encoder: each observation is a set of clauses of ``words`` word ids (tokenizer.py). A clause's
code is sum_k E_k[word_k]: one embedding table per word position, i.e. a linear layer over the
clause's positional one-hot words, which keeps "plate on kitchencounter" bound; then two ReLU
layers per clause. Clause
vectors are summed (padding clauses masked out) and passed through an MLP trunk. The pooled goal
clauses condition every clause code (a learned shift), so objects named in the goal are told apart
from look-alike distractors before pooling. Every op is a
gather, a sum or a small matmul, so the graph exports to ONNX as is.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class TDQN(nn.Module):
    def __init__(self, vocab_size: int, words: int, n_verbs: int, n_args: int, action_verb, action_arg0, action_arg1,
                 goal_tag: int, hidden: int = 128):
        super().__init__()
        self.training_fast_path = True
        self.vocab_size, self.words = int(vocab_size), int(words)
        # Position k of a clause uses rows [k * vocab, (k+1) * vocab); row 0 (the pad id at any position) stays 0.
        self.clause_embed = nn.Embedding(words * vocab_size, hidden, padding_idx=0)
        self.clause_bias = nn.Parameter(torch.zeros(hidden))
        # The goal clauses, pooled, shift every clause's code: "see plate on kitchencounter" reads
        # differently when the goal mentions the plate. This is what binds goal objects to what is seen.
        self.goal_tag = int(goal_tag)
        self.goal_bias = nn.Parameter(torch.zeros(hidden))
        self.goal_film = nn.Linear(hidden, hidden)
        # A second per-clause layer: one ReLU layer over summed embeddings cannot express
        # "this clause's object is one of the goal's objects AND it is inside that container".
        self.clause_mlp = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU())
        self.trunk = nn.Sequential(nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.q_verb = nn.Linear(hidden, n_verbs)
        # Object heads are conditioned on the template: one block of n_args scores per verb.
        self.n_verbs, self.n_args = int(n_verbs), int(n_args)
        self.q_arg0 = nn.Linear(hidden, n_verbs * n_args)
        self.q_arg1 = nn.Linear(hidden, n_verbs * n_args)
        self.register_buffer("offsets", torch.arange(words, dtype=torch.long) * vocab_size, persistent=False)
        self.register_buffer("action_verb", torch.as_tensor(action_verb, dtype=torch.long), persistent=False)
        verb = torch.as_tensor(action_verb, dtype=torch.long)
        self.register_buffer("action_arg0", verb * n_args + torch.as_tensor(action_arg0, dtype=torch.long),
                             persistent=False)
        self.register_buffer("action_arg1", verb * n_args + torch.as_tensor(action_arg1, dtype=torch.long),
                             persistent=False)
        with torch.no_grad():
            self.clause_embed.weight.mul_(0.1)
            for head in (self.q_verb, self.q_arg0, self.q_arg1):
                head.weight.mul_(0.1)
                head.bias.zero_()

    def encode(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens int64 [B, clauses, words] -> features [B, hidden]."""
        if torch.onnx.is_in_onnx_export() or not self.training_fast_path:
            return self.trunk(self.pooled_dense(tokens))
        return self.trunk(self.pooled_packed(tokens))

    def pooled_dense(self, tokens: torch.Tensor) -> torch.Tensor:
        """Reference path (and the exported graph): every clause row, padding masked out."""
        idx = (tokens + self.offsets) * (tokens > 0)  # pad -> row 0 at every position
        pre = self.clause_embed(idx).sum(2)  # [B, C, H] linear clause code
        present = (tokens[..., 0] > 0).unsqueeze(-1).to(pre.dtype)
        is_goal = (tokens[..., 0] == self.goal_tag).unsqueeze(-1).to(pre.dtype)
        goal = (torch.relu(pre + self.goal_bias) * is_goal).sum(1)  # [B, H]
        clause = self.clause_mlp(torch.relu(pre + self.clause_bias + self.goal_film(goal).unsqueeze(1)))
        return (clause * present).sum(1)

    def pooled_packed(self, tokens: torch.Tensor) -> torch.Tensor:
        """Same value as :meth:`pooled_dense`, computed on the non-padding clauses only (faster)."""
        b, c, w = tokens.shape
        flat = tokens.reshape(b * c, w)
        present = flat[:, 0] > 0
        rows = flat[present]
        owner = torch.arange(b, device=tokens.device).repeat_interleave(c)[present]
        pre = F.embedding_bag((rows + self.offsets) * (rows > 0), self.clause_embed.weight, mode="sum", padding_idx=0)
        is_goal = (rows[:, 0] == self.goal_tag).unsqueeze(-1).to(pre.dtype)
        goal = pre.new_zeros(b, pre.shape[1]).index_add_(0, owner, torch.relu(pre + self.goal_bias) * is_goal)
        clause = self.clause_mlp(torch.relu(pre + self.clause_bias + self.goal_film(goal)[owner]))
        return clause.new_zeros(b, clause.shape[1]).index_add_(0, owner, clause)

    def heads(self, tokens: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """q_verb [B, n_verbs], q_arg0 and q_arg1 [B, n_verbs * n_args] (block v scores the slot given verb v)."""
        h = self.encode(tokens)
        return self.q_verb(h), self.q_arg0(h), self.q_arg1(h)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """Q of every grounded action: [B, n_actions]."""
        qv, q0, q1 = self.heads(tokens)
        return qv[:, self.action_verb] + q0[:, self.action_arg0] + q1[:, self.action_arg1]


NEG = -1e9


def masked_q(q: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Q with invalid actions pushed to NEG (mask: bool or 0/1, same shape)."""
    return torch.where(mask.bool(), q, torch.full_like(q, NEG))


def make_tdqn(world, tokenizer, hidden: int = 128) -> TDQN:
    from vias.training.household.world import VERBS  # noqa: PLC0415 - the network itself is world-agnostic

    return TDQN(len(tokenizer.vocab), tokenizer.words, len(VERBS), len(world.names) + 1, world.action_verb,
                world.action_arg0, world.action_arg1, tokenizer.ids["<goal>"], hidden)
