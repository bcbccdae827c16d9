"""The recipes' application: environments, collectors, agents, builders, validation, run files.

Everything here serves ``recipes/train.py`` and needs the ``recipes`` extra
(``pip install "torchrl_sd[recipes]"``: Gymnasium with MuJoCo, DeepMind Control, Hydra, ...).
The library proper (the losses, masks, statistics, hook, transform and minibatch step in
:mod:`torchrl_sd`) never imports from here, so a TorchRL user who wants one loss class needs none
of it. This package's ``__init__`` imports nothing, so :mod:`torchrl_sd.report` can read run files
through :mod:`torchrl_sd.training.run_files` without torch.
"""
