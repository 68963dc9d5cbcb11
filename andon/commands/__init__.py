"""One module per `andon` subcommand; each imports only what that subcommand needs."""
