"""The wire: what crosses between a comat planning server and its clients, and nothing heavier than numpy.

- :mod:`comat_wire.errors`: the errors comat raises on purpose and the one table that gives each its HTTP
  status, REST error code and gRPC status code, read by the servers and by both clients;
- :mod:`comat_wire.agents`: :class:`~comat_wire.agents.AgentState`, one agent's view at plan time;
- :mod:`comat_wire.models`: model references and the one rule that picks their version (the registry's too), and
  :class:`~comat_wire.models.ModelShape`, the shapes a model plans with;
- :mod:`comat_wire.calls`: methods called with the arguments of what builds their request, spelled once;
- :mod:`comat_wire.rest`: REST request bodies and the errors a response stands for;
- :mod:`comat_wire.grpc`: the generated ``comat.v1`` code, client-side message conversions, status mapping.

It imports neither torch nor MuJoCo, so ``client`` (built on it) runs on a robot or a
game bot with the client-only install of ``docs/service.md``.
"""
