"""``comat registry``: list, show, publish, alias, tag, delete, verify and gc models in the registry (the local one
under ``--home``, or a shared one named by ``--index`` and ``--blobs``).

Exit codes: 0 success, 1 ``verify`` found problems, 2 a user error (unknown model, version or alias, a refused
operation, a malformed argument), reported as ``comat: error: ...`` on stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from typing import Any

from rich.console import Console
from rich.table import Table

from comat_core.errors import InvalidRequest
from comat_core.registry import ModelVersion, Registry, open_registry, parse_ref


def _console() -> Console:
    # Looked up per call so tests capturing sys.stdout see the output.
    return Console(file=sys.stdout, highlight=False, soft_wrap=True)


def _when(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).strftime("%Y-%m-%d %H:%M")


def _size(n_bytes: int) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{n_bytes} B"


def _key_value(text: str) -> tuple[str, str]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key, value


def _open(args: argparse.Namespace) -> Registry:
    return open_registry(args.home, index=args.index, blobs=args.blobs)


def _fmt_metrics(metrics: dict[str, float]) -> str:
    return ", ".join(f"{k}={v:.4g}" for k, v in sorted(metrics.items()))


def _fmt_tags(tags: dict[str, str]) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(tags.items()))


def cmd_list(args: argparse.Namespace) -> int:
    """Print one row per model."""
    models = _open(args).list_models()
    if not models:
        print("the registry is empty; publish an artifact with 'comat registry publish DIR --name NAME'")
        return 0
    table = Table(title="models")
    for col in ("name", "versions", "latest", "aliases", "updated (UTC)"):
        table.add_column(col)
    for m in models:
        aliases = ", ".join(f"@{a}={v}" for a, v in sorted(m.aliases.items()))
        table.add_row(m.name, str(m.n_versions), str(m.latest_version), aliases, _when(m.updated_at))
    _console().print(table)
    return 0


def _versions_table(name: str, versions: list[ModelVersion]) -> Table:
    table = Table(title=f"versions of {name}")
    for col in ("version", "aliases", "created (UTC)", "size", "weights", "tags", "metrics"):
        table.add_column(col, no_wrap=col in ("version", "created (UTC)", "size", "weights"))
    for v in versions:
        aliases = ", ".join(f"@{a}" for a in v.aliases)
        table.add_row(
            str(v.version),
            aliases,
            _when(v.created_at),
            _size(v.weights_size),
            v.weights_sha256[:10],
            _fmt_tags(v.tags),
            _fmt_metrics(v.metrics),
        )
    return table


def _detail_table(found: ModelVersion, manifest: dict[str, Any]) -> Table:
    table = Table(title=found.ref, show_header=False)
    table.add_column("field", style="bold")
    table.add_column("value")
    env = manifest.get("env_spec", {})
    cfg = manifest.get("model_config", {})
    dataset = manifest.get("dataset") or {}
    rows = [
        ("aliases", ", ".join(f"@{a}" for a in found.aliases) or "-"),
        ("created", f"{_when(found.created_at)} UTC"),
        (
            "env",
            f"{env.get('name')} ({env.get('n_agents')} agents, obs {env.get('obs_dim')}, "
            f"act {env.get('act_dim')} {env.get('action_kind')})",
        ),
        (
            "model",
            f"n_embd {cfg.get('n_embd')}, n_layer {cfg.get('n_layer')}, n_head {cfg.get('n_head')}, "
            f"context {cfg.get('context')}, T_p {cfg.get('context_len')}, T_h {cfg.get('horizon')}",
        ),
        ("dataset", f"{dataset.get('name', '-')} {str(dataset.get('sha256', ''))[:12]}"),
        ("weights", f"{found.weights_sha256} ({_size(found.weights_size)})"),
        ("manifest", found.manifest_sha256),
        ("tags", _fmt_tags(found.tags) or "-"),
        ("metrics", _fmt_metrics(found.metrics) or "-"),
    ]
    for key, value in rows:
        table.add_row(key, value)
    return table


def cmd_show(args: argparse.Namespace) -> int:
    """Print a version's details; for a bare name, the model's versions first."""
    registry = _open(args)
    ref = parse_ref(args.ref)
    found = registry.resolve(ref)
    if args.json:
        print(
            json.dumps(
                {**found.to_dict(), "manifest": registry.manifest(found.ref)}, indent=2, sort_keys=True
            )
        )
        return 0
    console = _console()
    if ref.is_bare:
        console.print(_versions_table(ref.name, registry.versions(ref.name)))
    console.print(_detail_table(found, registry.manifest(found.ref)))
    return 0


def cmd_publish(args: argparse.Namespace) -> int:
    """Publish an artifact directory."""
    registry = _open(args)
    before = {v.version for v in registry.index.list_versions(args.name)}
    found = registry.publish(args.artifact, args.name, aliases=args.alias, tags=dict(args.tag))
    aliases = "".join(f" @{a}" for a in found.aliases)
    if found.version in before:
        print(f"{found.ref} already holds this content; nothing new was published{aliases}")
    else:
        print(f"published {found.ref} (weights {found.weights_sha256[:12]}){aliases}")
    return 0


def cmd_alias(args: argparse.Namespace) -> int:
    """Point an alias at a version, or remove it."""
    registry = _open(args)
    if args.remove:
        old = registry.remove_alias(args.name, args.alias)
        print(f"removed {args.name}@{args.alias} (it pointed to {args.name}:{old})")
        return 0
    if args.version is None:
        raise InvalidRequest("alias needs a VERSION (or --remove)", field="version")
    registry.set_alias(args.name, args.alias, args.version)
    print(f"{args.name}@{args.alias} -> {args.name}:{args.version}")
    return 0


def cmd_tag(args: argparse.Namespace) -> int:
    """Set tags on a version."""
    registry = _open(args)
    found = registry.resolve(args.ref)
    for key, value in args.pairs:
        found = registry.tag(found.ref, key, value)
    print(f"{found.ref}: {_fmt_tags(found.tags)}")
    return 0


def cmd_delete(args: argparse.Namespace) -> int:
    """Delete an exact version."""
    _open(args).delete(args.ref)
    print(f"deleted {args.ref}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    """Re-hash every blob; exit 1 when anything is wrong."""
    registry = _open(args)
    problems = registry.verify()
    n_versions = len(registry.index.list_versions())
    for problem in problems:
        print(f"problem: {problem}")
    if problems:
        print(f"{len(problems)} problem(s) in {n_versions} version(s)", file=sys.stderr)
        return 1
    print(f"registry OK: {n_versions} version(s) verified")
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    """Remove unreferenced blobs and leftovers of interrupted publishes."""
    removed = _open(args).gc(older_than_s=args.older_than)
    print(f"removed {len(removed)} file(s)")
    return 0


def add_store_flags(parser: argparse.ArgumentParser | Any) -> None:
    """``--index URL`` and ``--blobs URL``: a shared registry instead of the embedded one under the home."""
    parser.add_argument(
        "--index", metavar="URL", default=None,
        help="registry index: postgresql://USER:PASSWORD@HOST:PORT/DB or sqlite:///PATH "
        "(default: $COMAT_INDEX, else the SQLite file under the home)",
    )
    parser.add_argument(
        "--blobs", metavar="URL", default=None,
        help="registry blob store: s3://BUCKET/PREFIX (endpoint and credentials from the AWS_* variables) or "
        "file:///PATH (default: $COMAT_BLOBS, else the directory under the home)",
    )


def add_parser(subparsers: Any) -> None:
    """Register ``comat registry`` and its subcommands."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--home", default=None, help="registry home (default: $COMAT_HOME or ~/.comat)")
    add_store_flags(common)
    parser = subparsers.add_parser("registry", help="list, publish and manage model versions")
    sub = parser.add_subparsers(dest="registry_command", metavar="ACTION", required=True)

    def action(name: str, func: Any, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, parents=[common], help=help_text, description=help_text)
        p.set_defaults(func=func)
        return p

    action("list", cmd_list, "list models with their version counts and aliases")
    p = action("show", cmd_show, "show a model's versions and one version's details")
    p.add_argument("ref", metavar="REF", help="NAME, NAME:VERSION or NAME@ALIAS")
    p.add_argument("--json", action="store_true", help="print the version and its manifest as JSON")
    p = action("publish", cmd_publish, "publish an artifact directory as the next version")
    p.add_argument(
        "artifact", metavar="ARTIFACT", help="directory holding model.safetensors and manifest.json"
    )
    p.add_argument("--name", required=True, help="model name")
    p.add_argument(
        "--alias", action="append", default=[], help="alias to point at the new version (repeatable)"
    )
    p.add_argument("--tag", action="append", default=[], type=_key_value, help="KEY=VALUE tag (repeatable)")
    p = action("alias", cmd_alias, "point NAME@ALIAS at VERSION (atomically), or remove it")
    p.add_argument("name", metavar="NAME")
    p.add_argument("alias", metavar="ALIAS")
    p.add_argument("version", metavar="VERSION", type=int, nargs="?")
    p.add_argument("--remove", action="store_true", help="remove the alias instead")
    p = action("tag", cmd_tag, "set KEY=VALUE tags on a version")
    p.add_argument("ref", metavar="REF")
    p.add_argument("pairs", metavar="KEY=VALUE", nargs="+", type=_key_value)
    p = action("delete", cmd_delete, "delete NAME:VERSION (refused while an alias points to it)")
    p.add_argument("ref", metavar="NAME:VERSION")
    action("verify", cmd_verify, "re-hash every blob and check the index; exit 1 on problems")
    p = action("gc", cmd_gc, "remove unreferenced blobs and partial writes")
    p.add_argument("--older-than", type=float, default=3600.0, help="only files older than this (seconds)")
