"""Versioned schema migrations of the registry's shared index, as numbered SQL files per database."""
