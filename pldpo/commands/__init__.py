"""The ``pldpo`` subcommands, one module each: ``add_arguments(parser)`` and ``run(args)``.

All argument parsing lives here; the work is done by the modules these call. Nothing here is
imported until its subcommand runs (``pldpo.cli``), so ``pldpo generate`` never imports torch.
"""
