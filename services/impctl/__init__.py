"""``impctl``: the operator's command line for the impedance stack.

Reads status, sets stiffness, damping, nullspace, reference and wrench on a running controller,
perturbs the simulated robot, follows events, and launches the stack (``impctl up``; ``impctl sim`` without the recorder).

Modules: ``cli`` (argument parsing and the commands), ``build`` (pure: arguments to messages),
``client`` (the zenoh side: confirming gets, sampling keys), ``render`` (human-readable output),
``launcher`` (the ``sim`` launcher of separate service processes), ``errors`` (``CliError``).
"""
