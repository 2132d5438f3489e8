"""Clients of the planning service and the evaluation client."""
