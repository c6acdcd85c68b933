"""One module per `irmpc` subcommand; see services/cli.py."""
