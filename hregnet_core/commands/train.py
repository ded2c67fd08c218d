"""``hregnet train``: the paper's staged training on any KITTI-format root."""
from __future__ import annotations

import argparse

HELP = "train HRegNet (detector, descriptor or registration stage) on KITTI-format data"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("roots", nargs="+", help="KITTI-format roots (real KITTI or `hregnet simulate` output)")
    parser.add_argument("--out", required=True, help="run folder: checkpoints, state, feature cache")
    parser.add_argument("--stage", default="registration", choices=["detector", "descriptor", "registration"])
    parser.add_argument("--train-sequences", nargs="+", default=["00", "01", "02", "03", "04", "05"])
    parser.add_argument("--val-sequences", nargs="*", default=["06", "07"])
    parser.add_argument("--init-features", help="feature weights to start from (e.g. the official kitti_feats.pth)")
    parser.add_argument("--init-weights", help="full checkpoint to start from (e.g. an earlier stage)")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--lr-halve-every", type=int, default=10, help="epochs between lr halvings")
    parser.add_argument("--alpha", type=float, default=1.8, help="rotation weight of the loss")
    parser.add_argument("--gap", type=int, default=10, help="frame gap of a pair")
    parser.add_argument("--gap-jitter", type=int, default=0, help="random gap in gap +- jitter")
    parser.add_argument("--rotation-aug-deg", type=float, default=0.0, help="random source yaw in +- deg")
    parser.add_argument("--reverse-fraction", type=float, default=0.0,
                        help="share of pairs registered backwards (later scan into earlier), as odometry does")
    parser.add_argument("--stride", type=int, default=1, help="take every n-th source frame")
    parser.add_argument("--max-pairs", type=int, help="cap the number of pairs per split")
    parser.add_argument("--num-points", type=int, default=16384)
    parser.add_argument("--voxel-size", type=float, default=0.3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--cache-dir", help="feature cache folder (default OUT/feature_cache)")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last_state.pt")
    parser.add_argument("--refine-gt-icp", action="store_true",
                        help="refine each pair's ground truth by point-to-plane ICP first, as the paper "
                             "did for KITTI (for real data; simulated poses are exact)")
    parser.add_argument("--feature-layers", nargs="+", type=int, default=[1, 2, 3],
                        help="layers a detector or descriptor stage trains (default all three)")
    parser.add_argument("--heads", nargs="+", default=["coarse", "fine2", "fine1"],
                        choices=["coarse", "fine2", "fine1"],
                        help="heads the registration stage trains (default all three)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from hregnet_core.training.trainer import TrainConfig, Trainer

    config = TrainConfig(
        roots=args.roots, out_dir=args.out, train_sequences=args.train_sequences,
        val_sequences=args.val_sequences, stage=args.stage, init_features=args.init_features,
        init_weights=args.init_weights, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        lr_halve_every=args.lr_halve_every, alpha=args.alpha, gap=args.gap,
        gap_jitter=args.gap_jitter, rotation_aug_deg=args.rotation_aug_deg,
        reverse_fraction=args.reverse_fraction, stride=args.stride,
        max_pairs=args.max_pairs, num_points=args.num_points, voxel_size=args.voxel_size,
        seed=args.seed, device=args.device, cache_dir=args.cache_dir, resume=args.resume,
        refine_gt_icp=args.refine_gt_icp, feature_layers=args.feature_layers,
        heads=args.heads)
    trainer = Trainer(config)
    history = trainer.run(progress=not args.no_progress)
    if trainer.rank == 0 and history:
        last = history[-1]
        print(f"trained {last['epoch']} epochs: train loss {last['train_loss']:.4f}, "
              f"val loss {last['val_loss']}, {last['pairs_per_s']:.2f} pairs/s; "
              f"best checkpoint {trainer.out / 'best.safetensors'}")
    return 0
