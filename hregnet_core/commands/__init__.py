"""The subcommands of ``hregnet``, one module each."""
