"""Experiments over the whole stack: the paper's grid (``comat experiment``), trained with :mod:`comat_core` and
evaluated through :mod:`client`'s transports. It sits above both, so neither imports it; ``comat`` finds its
subcommand through the ``comat.commands`` entry point."""
