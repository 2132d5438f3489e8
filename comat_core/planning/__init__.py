"""Planning: from a request to actions.

``request`` validates requests and encodes them into planner rows; ``planner`` is the beam search (and the greedy
COMAT-BC mode) over a trained model, with the ``steppers`` that generate one token at a time (pure torch, or the
native CPU ``kernels``) and ``sampling``'s helpers; ``service`` is the planning service that queues requests per
model version, batches them into planner calls and enforces the server's limits.
"""
