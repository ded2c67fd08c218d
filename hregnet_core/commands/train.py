"""``hregnet train``: the paper's staged training on any KITTI-format root.

Its options are ``TrainConfig``'s fields (hregnet_core/training/config.py), with their
defaults, help and choices.
"""
from __future__ import annotations

import argparse

from hregnet_core.config import add_arguments as add_config_arguments
from hregnet_core.config import from_arguments
from hregnet_core.training.config import TrainConfig

HELP = "train HRegNet (detector, descriptor or registration stage) on KITTI-format data"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser, TrainConfig, positional=("roots",), required=("out_dir",))
    parser.add_argument("--no-progress", action="store_true", help="no progress on stderr")


def run(args: argparse.Namespace) -> int:
    from hregnet_core.training.trainer import Trainer

    trainer = Trainer(from_arguments(TrainConfig, args))
    history = trainer.run(progress=not args.no_progress)
    if trainer.rank == 0 and history:
        last = history[-1]
        print(f"trained {last['epoch']} epochs: train loss {last['train_loss']:.4f}, "
              f"val loss {last['val_loss']}, {last['pairs_per_s']:.2f} pairs/s; "
              f"best checkpoint {trainer.out / 'best.safetensors'}")
    return 0
