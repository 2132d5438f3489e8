"""The planning service: REST and gRPC transports over comat_core's PlanningService."""
