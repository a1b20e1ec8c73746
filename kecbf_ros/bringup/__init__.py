"""Starting the stack: scenarios, processes, ``kecbf run``, the experiments and the bench."""
