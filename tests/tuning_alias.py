"""In a clone the tests import ``tuning.X``; the command line (``diffwmr_cli``) imports the
installed name ``diffwmr_tuning.X``. This finder makes both names one module object, not two
copies of the same code: a test's ``monkeypatch`` of ``tuning.run`` reaches the command, and
nothing is loaded or compiled twice."""

import importlib
import importlib.abc
import importlib.util
import sys


class TuningAlias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, name, path=None, target=None):
        if name == "tuning" or name.startswith("tuning."):
            return importlib.util.spec_from_loader(name, self)
        return None

    def create_module(self, spec):
        module = importlib.import_module(f"diffwmr_{spec.name}")
        spec.loader_state = module.__spec__  # the import machinery sets the alias's spec
        return module

    def exec_module(self, module):
        module.__spec__ = module.__spec__.loader_state  # (executed under its own name)


def install():
    if not any(isinstance(f, TuningAlias) for f in sys.meta_path):
        sys.meta_path.insert(0, TuningAlias())
