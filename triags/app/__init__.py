"""The application layer: what composes the library into runs a user starts.

``pipeline`` (scene -> trained model, renders, mesh, metrics, report), ``suite`` (a benchmark's
scenes and the paper's tables), ``report`` (report.html), ``cli`` (the ``triags`` entry point)
and ``commands/`` (one module per command). Nothing in the library (``cameras``, ``native``,
``render``, ``data``, ``model``, ``losses``, ``mesh``, ``eval``) or in ``train`` imports this
package; ``tests/test_layers.py`` holds that rule.
"""
