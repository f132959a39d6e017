"""The pipeline stages: one thin module per DVC stage and `lapcam` subcommand (arguments, I/O, figures)."""
