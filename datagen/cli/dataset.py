"""``haul dataset ...``: info, validate, export, import, push, split, merge.

Each handler takes the parsed arguments and returns an exit code; a bad input
raises :class:`~datagen.dataset.errors.DatasetError`, which ``haul`` prints as
one line. ``--json`` prints exactly one JSON document on stdout.
"""

from __future__ import annotations

import argparse
import logging

from datagen.cli.output import emit_json

log = logging.getLogger(__name__)


def cmd_info(args: argparse.Namespace) -> int:
    from datagen.dataset.validate import dataset_info, info_text

    doc = dataset_info(args.dir)
    if args.json:
        emit_json(doc)
    else:
        print(info_text(doc))
    return 0


def cmd_validate(args: argparse.Namespace) -> int:
    from datagen.dataset.validate import validate, validate_text

    rep = validate(args.dir)
    if args.json:
        emit_json(rep)
    else:
        print(validate_text(rep))
    return 0 if rep["ok"] else 1


def cmd_export(args: argparse.Namespace) -> int:
    from datagen.dataset.motion import export_dataset

    doc = export_dataset(args.dir, args.out, fmt=args.format, fps=args.fps)
    if args.json:
        emit_json(doc)
    else:
        print(f"exported {len(doc['files'])} episodes as {doc['format']} "
              f"({doc['fps']:g} fps) to {doc['out']}")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    from datagen.dataset.motion import import_motions

    doc = import_motions(args.path, args.out, fmt=args.format, fps=args.fps)
    if args.json:
        emit_json(doc)
    else:
        print(f"imported {doc['episodes']} motions ({doc['frames']} frames) from "
              f"{args.path} as a haul dataset at {doc['out']}")
    return 0


def cmd_push(args: argparse.Namespace) -> int:
    from datagen.dataset.ops import push

    doc = push(args.dir, repo_id=args.repo_id, private=args.private,
               local_target=args.local_target)
    if args.json:
        emit_json(doc)
    elif args.local_target:
        print(f"wrote the {len(doc['files'])} files a push to {args.repo_id} would upload "
              f"into {doc['target']}")
    else:
        print(f"pushed {len(doc['files'])} files to {doc['url']} (tag {doc['tag']})")
    return 0


def cmd_split(args: argparse.Namespace) -> int:
    from datagen.dataset.ops import split

    doc = split(args.dir, args.out, val_fraction=args.val_fraction, where=args.where,
                seed=args.seed)
    if args.json:
        emit_json(doc)
    else:
        parts = ", ".join(f"{k}: {v['episodes']} episodes" for k, v in doc["parts"].items())
        print(f"split {args.dir} into {doc['out']} ({parts})")
    return 0


def cmd_merge(args: argparse.Namespace) -> int:
    from datagen.dataset.ops import merge

    doc = merge(args.dirs, args.out)
    if args.json:
        emit_json(doc)
    else:
        print(f"merged {len(args.dirs)} datasets into {doc['out']} ({doc['episodes']} episodes, "
              f"{doc['frames']} frames)")
    return 0


def register(subparsers) -> None:
    """Add ``dataset`` and its subcommands to the ``haul`` parser's subparsers."""
    from datagen.dataset.motion import FORMATS

    ds = subparsers.add_parser("dataset", help="info, validate, export, import, push, split, "
                               "merge")
    sub = ds.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")

    p = sub.add_parser("info", help="episodes, objects, masses, gates, critical masses")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("validate", help="check schema, values, indices and files")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("export", help="motions as mjlab's tracking npz (the object under "
                       "holosoma's keys) or Unitree CSV")
    p.add_argument("dir")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--out", required=True, help="folder for one file per episode")
    p.add_argument("--fps", type=float, help="unitree-csv frame rate (default 30)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("import", help="external robot motions as a haul dataset: Unitree CSV, "
                       "mjlab or holosoma npz (with its object trajectory)")
    p.add_argument("path", help="a motion file or a folder of them")
    p.add_argument("--format", required=True, choices=FORMATS)
    p.add_argument("--out", required=True)
    p.add_argument("--fps", type=float,
                   help="input frame rate (unitree-csv default 30; npz files carry theirs)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("push", help="upload to the Hugging Face Hub, card included")
    p.add_argument("dir")
    p.add_argument("--repo-id", required=True, metavar="OWNER/NAME")
    p.add_argument("--private", action="store_true")
    p.add_argument("--local-target", metavar="DIR",
                   help="copy exactly what would be uploaded into DIR instead (no network)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_push)

    p = sub.add_parser("split", help="train/validation by episode, or a --where filter")
    p.add_argument("dir")
    p.add_argument("--out", required=True)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--val-fraction", type=float, metavar="F")
    g.add_argument("--where", metavar="EXPR",
                   help="e.g. object=scaffold_frame,mass=2..4 (object=A|B, mass=LO..HI)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_split)

    p = sub.add_parser("merge", help="merge datasets of the same schema")
    p.add_argument("dirs", nargs="+", metavar="DIR")
    p.add_argument("--out", required=True)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_merge)
