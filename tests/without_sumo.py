"""Run a module the way `python -m MODULE ARGS...` does, with SUMO and torch unimportable:

    python tests/without_sumo.py MODULE ARGS...

What a roadside computer has: no sumo, sumolib, libsumo, traci or torch. Any attempt to import
one fails with ModuleNotFoundError, and at exit the attempted names are printed on stderr after
BLOCKED_IMPORTS_ATTEMPTED, so an attempt that some code caught and survived still shows.
"""
import atexit
import runpy
import sys

BLOCKED = ("sumo", "sumolib", "libsumo", "traci", "torch")
MARK = "BLOCKED_IMPORTS_ATTEMPTED"
attempted: list[str] = []


class Blocker:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            attempted.append(name)
            raise ModuleNotFoundError(f"{name} is not installed here", name=name)
        return None


@atexit.register
def _report() -> None:
    if attempted:
        print(f"{MARK}: {', '.join(dict.fromkeys(attempted))}", file=sys.stderr, flush=True)


if __name__ == "__main__":
    sys.meta_path.insert(0, Blocker())
    module = sys.argv[1]
    sys.argv = [module, *sys.argv[2:]]
    runpy.run_module(module, run_name="__main__", alter_sys=True)
