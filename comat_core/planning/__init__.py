"""Planning: from a request to actions.

``settings`` is the one table of planner settings (and ``PlannerConfig``); ``request`` validates requests and
encodes them into planner rows; ``planner`` is the beam search (and the greedy COMAT-BC mode) over a trained model,
with the ``steppers`` that generate one token at a time (pure torch, or the native CPU ``kernels``) and
``sampling``'s helpers; ``bc_policy`` plays a BC-MLP as a planner; ``service`` is the planning service that queues
requests per model version and cost class (``scheduling``), batches them into planner calls on its ``worker``
threads and enforces the server's limits.
"""
