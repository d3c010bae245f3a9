"""The argument parsers of the hcap commands, one module per command group; each names its handler
(``set_defaults(handler="hcap.cli.<group>:fn")``), which :func:`hcap.cli.main` imports by name when
the command runs, so building the parsers imports argparse and the argument types only."""
