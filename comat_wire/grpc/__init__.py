"""The gRPC wire: generated ``comat.v1`` code (``_gen``), client-side conversions (``messages``), and the
status codes of comat's errors (``status``)."""
