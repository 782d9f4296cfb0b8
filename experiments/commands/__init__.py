"""The sub-commands of the ``impep`` CLI, one module each.

Every module defines ``register(subparsers)``, which adds its parser and sets ``func`` (a
callable taking the parsed ``argparse.Namespace`` and returning an exit status). The CLI
(:mod:`impep.experiments.cli`) discovers them, so a new command is a new module here.
"""
