"""Implicit Q-Learning (Kostrikov et al. 2021) as the Preference Transformer code runs it.

In the CORL layout, one small module per part, read in this order: `config`, `data` (the dataset
as a transition table), `networks`, `learner` (the update), `train` (the loop with checkpoints); `batched` and `train_batched`
train K agents as one stacked network. Numerics follow the official IQL code that PT ships
(`ikostrikov/implicit_q_learning`, `learner.py`, `critic.py`, `actor.py`, `policy.py`, `common.py`,
`configs/*.py`; docs/fidelity.md lists where ptrl departs from it):

- V: expectile regression of min(Q1, Q2) of the *target* critic on V(s).
- Q: TD regression on r + γ · mask · V(s'), with the V *just updated* in the same step
  (`update_order="official"`, learner.py's order: V first, then actor and critic read the new V).
  `update_order="joint"` uses the pre-update V (CORL's order) so all three losses share one backward.
- π: advantage-weighted regression, weights exp(β · (Q_target − V)) clipped at 100, on a Gaussian with
  a tanh'd mean and a state-independent log-std clipped to [−5, 2].
- All Dense layers orthogonal(√2), biases 0 (common.py `default_init`); log-stds start at 0; the
  target critic starts equal to the critic. Adam 3e-4 everywhere; the actor's lr follows
  optax.cosine_decay_schedule(3e-4, max_steps) (to 0).
- masks = 1 − terminals (true terminals only; timeouts are not terminal); actions clipped to ±(1 − 1e-5).

Speed on a CPU (see benchmarks/iql.py): the twin critics are one stacked-weight ensemble (one batched
matmul per layer), each batch is one `index_select` from a preallocated table whose columns
[s | a | r | mask | s'] make (s, a) a view, losses that are disjoint share one backward, and Adam
is the fused kernel. Use one torch thread per process.

`IQLConfig(precision="bf16")` runs the forward and backward of the three *trained* networks under
CPU bf16 autocast (bf16 GEMM inputs, fp32 accumulation; ≈ 2× the fp32 GEMM rate on AVX512-BF16),
with fp32 master weights, gradients, Adam state and losses. The no-grad forwards that make the
targets (target critic → V's regression target and the AWR weights; V(s') in the TD target; the
re-evaluated V in the official order) stay fp32, because exp(β · advantage) amplifies their
rounding. Default "fp32" (the official numerics); see BENCHMARKS.md for speed and the learning check.
`precision="auto"` is bf16 on CPUs with bf16 units (AMX / AVX512-BF16) and fp32 elsewhere, where
emulated bf16 is ~12x slower than fp32 (`ptrl.precision`).
"""
from ptrl.rl.iql.batched import BatchedIQL, BatchedTable, GroupedIQL
from ptrl.rl.iql.config import AGENT_JSON, AGENT_WEIGHTS, CHECKPOINT_NAME, FORMAT, IQLConfig
from ptrl.rl.iql.data import TransitionTable, previous_rewards, transition_table
from ptrl.rl.iql.learner import IQL, IQLPolicy, load_policy, save_agent
from ptrl.rl.iql.networks import (
    IQLMLP,
    FlatAdam,
    FlatParameters,
    GaussianPolicy,
    IQLCriticEnsemble,
    cosine_lr,
    expectile_loss,
)
from ptrl.rl.iql.train import IQLResult, train_iql
from ptrl.rl.iql.train_batched import train_iql_batched

__all__ = [
    "AGENT_JSON", "AGENT_WEIGHTS", "BatchedIQL", "BatchedTable", "CHECKPOINT_NAME", "FORMAT", "FlatAdam", "FlatParameters", "GaussianPolicy", "GroupedIQL",
    "IQL", "IQLConfig", "IQLCriticEnsemble", "IQLMLP", "IQLPolicy", "IQLResult", "TransitionTable", "cosine_lr",
    "expectile_loss", "load_policy", "previous_rewards", "save_agent", "train_iql", "train_iql_batched",
    "transition_table"
]
