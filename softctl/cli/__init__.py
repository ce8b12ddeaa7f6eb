"""The ``softctl`` command line (typer). Entry point: :func:`softctl.cli.main.main`."""
