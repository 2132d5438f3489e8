"""The gRPC transport: ``comat.v1.Planner`` (unary plans, per-agent streaming sessions, model listing).

``server.start_grpc_server`` builds and starts it; ``_gen`` holds the code generated from
``proto/comat/v1/planner.proto`` by ``scripts/gen_proto.py``.
"""
