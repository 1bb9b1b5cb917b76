"""The fitness of a policy: train on D_syn(P), score on the target (the search's default
fitness function is ``autosynth.fitness:run_trial``).

- `settings`: the config read once and checked (`read_settings`), checkpoint keys;
- `training`: the surrogate's training and Chamfer scoring of clouds;
- `scoring`: a surrogate trial's scores at each score point, the tail mean;
- `checkpoints`: a trial's training state, through `autosynth.checkpoint_io`;
- `trial`: one trial (`run_trial`), repeats;
- `registration`: eq. 1 of the paper as a fitness (``fitness.score: registration``).
"""

from .settings import SCORES, fitness_score
from .trial import check_config, run_trial

__all__ = ["SCORES", "check_config", "fitness_score", "run_trial"]
