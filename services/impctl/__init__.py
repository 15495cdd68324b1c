"""``impctl``: the operator's command line for the impedance stack.

Reads status, sets stiffness, damping, nullspace, reference and wrench on a running controller,
perturbs the simulated robot, follows events, and launches the stack (``impctl up``; ``impctl sim`` without the recorder).

Modules: ``cli`` (argument parsing and the commands), ``build`` (pure: arguments to messages),
``client`` (the zenoh side, built on the ``impedance_stack`` client, plus ``status``), ``render``
(human-readable output), ``cmd_plot`` (``plot`` and ``render`` of a recording),
``launcher`` (the ``sim`` launcher of separate service processes), ``errors`` (``CliError``).
"""
