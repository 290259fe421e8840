"""The command layer: one module per ``dreamer-sac`` subcommand that is not an experiment
(:mod:`dreamer_sac.cli` parses the flags and dispatches here)."""
