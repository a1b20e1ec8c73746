"""The sim's compiled arithmetic (``_fci_loops.c``, built in place by ``make setup``), or
None where it was not built (no C compiler): command_path.py then runs its numpy, the
reference either way (test_fci_loops compares the two). ``loops`` is the one switch: the
tests set it to None for the reference."""

try:
    from sim_bridge import _fci_loops as loops
except ImportError:
    loops = None
