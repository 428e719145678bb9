"""``sb3-pref actions``: a dataset, or a SAC collection's checkpoint, as its env's actions. ``export`` writes a
collected dataset's action record (a few per cent of its size); ``replay`` rebuilds the dataset from one by stepping
the env, checked against its fingerprint (sb3_pref.data.collect.replay). ``pack`` and ``unpack`` do the same for a
running collection's latest checkpoint, so that it continues on another machine (sb3_pref.data.collect.portable)."""

from __future__ import annotations

import argparse

from sb3_pref.data.collect import portable
from sb3_pref.data.collect.replay import export_actions, read_actions, replay_actions


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True, metavar="{export,replay,pack,unpack}")
    exp = sub.add_parser("export", help="write DATASET's action record to OUT",
                         description="write DATASET's action record (actions, episode lengths, metadata, card, "
                                     "fingerprint) to OUT")  # fmt: skip
    exp.add_argument("dataset", help="a dataset .npz collected by sb3-pref (one seeded env's consecutive episodes)")
    exp.add_argument("out", help="the action record (.npz)")
    exp.add_argument("--force", action="store_true", help="overwrite OUT")
    rep = sub.add_parser("replay", help="rebuild the dataset of an action record by stepping its env",
                         description="rebuild the dataset of an action record by stepping its env; fails, naming "
                                     "the first episode that differs, unless the rebuilt arrays are the recorded "
                                     "ones")  # fmt: skip
    rep.add_argument("record", help="an action record (sb3-pref actions export)")
    rep.add_argument("--out", required=True, help="the rebuilt dataset (.npz, with its card beside it)")
    rep.add_argument("--force", action="store_true", help="overwrite --out")
    rep.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    pk = sub.add_parser("pack", help="pack a SAC collection's latest checkpoint into OUT, small enough to commit",
                        description="pack the latest checkpoint in CHECKPOINT_DIR (a collection's --checkpoint-dir; "
                                    "--lire: OUT.run.ckpt) into OUT: SAC's state, the replay buffer's actions and "
                                    "a hash of every array left out; packing into the same OUT again adds the new "
                                    "steps' actions as a chunk of their own")  # fmt: skip
    pk.add_argument("checkpoint_dir")
    pk.add_argument("out", help="a folder")
    pk.add_argument("--force", action="store_true", help="replace OUT's pack of another collection")
    up = sub.add_parser("unpack", help="rebuild a packed checkpoint into CHECKPOINT_DIR by stepping its env",
                        description="rebuild a packed checkpoint into CHECKPOINT_DIR by stepping its env through "
                                    "the packed actions, checked array by array; then rerun the collection's "
                                    "command, which resumes from it")  # fmt: skip
    up.add_argument("packed", help="a folder written by sb3-pref actions pack")
    up.add_argument("checkpoint_dir")
    up.add_argument("--force", action="store_true", help="replace a checkpoint CHECKPOINT_DIR holds")


def run(args: argparse.Namespace) -> int:
    if args.action == "export":
        path = export_actions(args.dataset, args.out, force=args.force)
        record = read_actions(path)
        print(f"Wrote {path}: {len(record['actions'])} actions in {len(record['episode_lengths'])} episodes of "
              f"{record['metadata']['env']} (seed {record['metadata']['seed']}), fingerprint {record['fingerprint']}")
        return 0
    if args.action == "pack":
        out = portable.pack(args.checkpoint_dir, args.out, force=args.force)
        manifest = portable.read_manifest(out)
        size = sum(p.stat().st_size for p in out.iterdir())
        print(f"Packed {args.checkpoint_dir} (step {manifest['step']}) into {out}: {size / 1e6:.1f} MB, "
              f"{len(manifest['action_chunks'])} action chunks")  # fmt: skip
        return 0
    if args.action == "unpack":
        ckpt = portable.unpack(args.packed, args.checkpoint_dir, force=args.force)
        print(f"Rebuilt {ckpt} from {args.packed}: every array matches the packed run's")
        return 0
    replay_actions(args.record, args.out, force=args.force, progress=not args.no_progress)
    return 0
