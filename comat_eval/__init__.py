"""``comat-eval``: episodes of a task played with a published model, through a planner in this process or a
running ``comat-serve``, and the ``make demo`` run.

Heavier than :mod:`client`, which it builds on: it steps the environments (MuJoCo, SMAX) through
``comat_core``'s episode loop and, for ``--local``, plans with torch.

- :mod:`comat_eval.evaluate`: the ``comat-eval`` command, the episode loop over a transport and the result JSON;
- :mod:`comat_eval.transports`: how it reaches a planner (in-process, REST, gRPC unary or streams, decentralized);
- :mod:`comat_eval.demo`: ``python -m comat_eval.demo``, serve the bundled model and drive an episode through it.
"""
