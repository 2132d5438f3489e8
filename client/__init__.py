"""What a robot or a game bot runs to be planned for: the REST and gRPC clients and the decentralized agent, on
:mod:`comat_wire` alone (no torch, no MuJoCo; ``client/requirements.txt`` is their whole install).

Playing whole episodes (``comat-eval``, with the environments and the library) is :mod:`comat_eval`.
"""
