"""Code generated from proto/comat/v1/planner.proto by scripts/gen_proto.py (checked in; do not edit)."""
