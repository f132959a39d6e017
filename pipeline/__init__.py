"""Pipeline stages of lapcam and the `lapcam` command-line program (one subcommand per stage)."""
