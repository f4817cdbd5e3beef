"""The ``wosplan`` command line (``wosplan.cli.main:main``)."""
