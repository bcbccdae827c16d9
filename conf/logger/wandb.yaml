backend: wandb
project: torchrl_sd
mode: offline           # online needs network access and `wandb login`
