"""Shared fixtures.

CLI: ``cli(*args)`` runs ``kneeaan --home <tmp>/home ARGS`` in-process and returns
(exit code, stdout, stderr); ``cli.home`` is that data root.

MPC: one cache directory per test session, and one compiled solver per problem structure
(``mpc_solver(settings, params)`` returns a fresh, reset solver object bound to the cached
library, so each structure is compiled once per session).
"""

import pytest


@pytest.fixture(scope="session")
def mpc_cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("mpc-cache")


@pytest.fixture(scope="session")
def mpc_solver(mpc_cache_dir):
    from kneeaan.mpc import MpcSolver

    def make(settings, params):
        return MpcSolver.build(settings, params, cache_dir=mpc_cache_dir)

    return make


@pytest.fixture
def cli(tmp_path, capsys):
    from kneeaan.cli import main

    home = tmp_path / "home"

    def run(*args):
        try:
            main(["--home", str(home), *args])
            code = 0
        except SystemExit as exc:
            code = exc.code
        out, err = capsys.readouterr()
        return code, out, err

    run.home = home
    return run
