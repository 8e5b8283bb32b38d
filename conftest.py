"""Collection of the package modules' doctests (``--doctest-modules``): a module whose optional library is not
installed is left out (its own tests in ``tests/clients`` import it, in the slow tier with the ``clients`` extra)."""

import importlib.util

collect_ignore = [] if importlib.util.find_spec("torchrl") else ["shields/integrations/torchrl.py"]
