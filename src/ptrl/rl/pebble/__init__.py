"""PEBBLE (Lee, Smith & Abbeel 2021) with Preference Transformer rewards, in a few small modules.

Online preference-based RL as the PT paper's Hopper backflip (Kim et al. 2023, §5.4): SAC first
maximises a k-NN state-entropy reward to collect diverse behaviour (unsupervised pre-training);
then, every `feedback_every` steps, M segment pairs are drawn from the replay buffer, labelled by a
teacher (scripted, or humans through the labelling app), the reward model is trained on all labels
so far, the WHOLE replay buffer is relabelled with it (`ptrl.relabel`, exact windows inside each
episode), and SAC continues on the relabelled buffer. The critic is reset once, after pre-training,
as PEBBLE does. New transitions get the current model's reward online: for a non-Markovian PT, the
reward of step t uses its window of up to H previous steps in the current episode, exactly the
window `ptrl.relabel.relabel` gives it later.

Stage boundaries and checkpoints fall on episode ends, so no episode is ever half-relabelled and a
killed run resumes from `run_dir/checkpoint/` with buffer, agent, reward models, labels and every RNG
as they were. Human labels live in the app's database, so a resumed run finds them again.

Sources of the defaults (docs/pebble.md): the PT paper (10k steps of
pre-training, feedback every 10k steps, 100 queries per stage, 300 in all, PT with 3 layers / 8
heads, 100 epochs per stage) and B-Pref's PEBBLE code (1000 random seed steps,
k = 5, running-std normalisation, candidate pool 10× M for the disagreement / entropy samplers, an
ensemble of 3, first batch uniform, 100 agent updates right after the critic reset).

Modules: `config` (PebbleConfig and presets), `queries` (which segment pairs to ask about), `loop`
(the training loop and its checkpoint). The reward ensemble is `ptrl.training.ensemble`, the humans'
teacher `ptrl.label.teacher`, the run's report `ptrl.analysis.pebble_report`.
"""
from ptrl.rl.pebble.config import PRESETS, SAMPLERS, PebbleConfig, pebble_preset, task_spec
from ptrl.rl.pebble.loop import PebbleState, all_labels, reset_critic, run_pebble, sac_update
from ptrl.rl.pebble.queries import (
                                    disagreement_scores,
                                    entropy_scores,
                                    preference_probs,
                                    sample_pairs,
                                    select_queries,
                                    top_indices,
                                    valid_starts,
)

__all__ = ["PRESETS", "SAMPLERS", "PebbleConfig", "PebbleState", "all_labels", "disagreement_scores",
           "entropy_scores", "pebble_preset", "preference_probs", "reset_critic", "run_pebble", "sac_update",
           "sample_pairs", "select_queries", "task_spec", "top_indices", "valid_starts"]
