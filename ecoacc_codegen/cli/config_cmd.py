"""``ecoacc config show|keys``: the effective configuration and what each key means."""

from __future__ import annotations

import argparse

from ..config import config_to_toml, describe_keys, example_configs, load_config


def add_parser(sub: argparse._SubParsersAction, common: argparse.ArgumentParser) -> None:
    parser = sub.add_parser(
        "config",
        help="show the effective configuration",
        description="Show the effective configuration, list its keys, or list the shipped "
        "example vehicles ('ecoacc config show --config builtin:mc_ac59_1300kg').",
    )
    actions = parser.add_subparsers(dest="action", required=True, metavar="ACTION")
    show = actions.add_parser("show", parents=[common], help="print the effective config (TOML)")
    show.set_defaults(handler=_show)
    keys = actions.add_parser("keys", parents=[common], help="list every key, default, meaning")
    keys.set_defaults(handler=_keys)
    examples = actions.add_parser(
        "examples",
        help="list the shipped example vehicles (use one with --config builtin:NAME)",
    )
    examples.set_defaults(handler=_examples)


def _show(args: argparse.Namespace) -> int:
    print(config_to_toml(load_config(args.config)), end="")
    return 0


def _examples(args: argparse.Namespace) -> int:
    for name, summary in example_configs().items():
        print(f"builtin:{name}  {summary}")
    return 0


def _keys(args: argparse.Namespace) -> int:
    load_config(args.config)  # a bad --config is reported, not ignored
    rows = describe_keys()
    width = max(len(key) for key, _, _ in rows)
    for key, default, doc in rows:
        print(f"{key.ljust(width)}  {default!r:>34}  {doc}")
    return 0
