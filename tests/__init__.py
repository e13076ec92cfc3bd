"""The test suite as a package, so that ``tests.helpers`` imports from any folder and each
folder's conftest.py is a module of its own (tests.render.conftest, tests.train.conftest, ...)."""
