"""Subcommand modules of the ``safefilter`` command line (each exposes ``main(argv)``)."""
