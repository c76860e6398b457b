"""`dynslam config`: list every config key with its default, or print a resolved config."""

from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("config", help="list config keys and defaults, or resolve a config file",
                       description="Without options, list every config key, its default and what it does. "
                                   "With --config/--set, print the resolved config as YAML.")
    p.add_argument("--config", metavar="FILE", help="YAML file of overrides")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one key, e.g. --set odometry.method=dvo (repeatable)")
    p.set_defaults(func=run)


def run(args) -> int:
    from dynslam.config import describe_keys, dump_config, load_config

    if args.config or args.overrides:
        print(dump_config(load_config(args.config, args.overrides)), end="")
    else:
        print(describe_keys())
    return 0
