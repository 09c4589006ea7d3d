"""The command line: commands, figures and reports (the only code that prints or draws)."""
