"""``dextele vlm``: ask a backend for a grip force by hand, list the backends."""

from __future__ import annotations

import time

import click

from dextele.cli import echo_json


@click.group("vlm")
def vlm_group() -> None:
    """Vision-language backends: ask for an object's grip force, list the backends."""


@vlm_group.command("ask")
@click.argument("image", type=click.Path(dir_okay=False))
@click.option("--backend",
              help="Backend name (default: $DEXTELE_VLM_BACKEND, else registry.yaml defaults.vlm_backend).")
@click.option("--object", "object_hint",
              help="The object's label (the catalog backend needs it; others get it as a hint).")
@click.option("--base-url", help="API root, e.g. https://ark.cn-beijing.volces.com/api/v3 (openai, ollama).")
@click.option("--model", help="Model name, e.g. doubao-seed-1-6-vision-250815 (openai, ollama).")
@click.option("--api-key-env", help="NAME of the environment variable holding the API key (openai).")
@click.option("--timeout", "timeout_s", type=float,
              help="Deadline of the whole request, retries included [s] (openai, ollama).")
@click.option("--retries", type=int, help="Retries on 429/5xx/timeouts (openai, ollama).")
@click.option("--catalog", type=click.Path(dir_okay=False), help="Catalog YAML instead of the built-in one (catalog).")
@click.option("--force-range", nargs=2, type=float, default=None, metavar="MIN MAX",
              help="The hand's grip force range [g]; replies are clamped into it (default 10 1000).")
@click.option("--fallback-force", type=float, default=None,
              help="Conservative target when the backend fails [g] (with --fallback; default 50).")
@click.option("--fallback", "use_fallback", is_flag=True,
              help="On a backend error print the fallback target instead of failing.")
@click.option("--repeat", type=click.IntRange(min=1), default=1, help="Ask this many times (one latency each).")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def vlm_ask(image, backend, object_hint, base_url, model, api_key_env, timeout_s, retries, catalog,
            force_range, fallback_force, use_fallback, repeat, as_json) -> None:
    """Ask a backend what IMAGE shows and what grip force it needs; print the latency of each call."""
    from dextele.errors import VLMError
    from dextele.vlm.base import GraspContext
    from dextele.vlm.errors import VLMInputError
    from dextele.vlm.config import make_backend
    from dextele.vlm.fallback import ask_with_fallback
    from dextele.vlm.image import load_image

    rgb = load_image(image)
    vlm = make_backend(backend, base_url=base_url, model=model, api_key_env=api_key_env, timeout_s=timeout_s,
                       retries=retries, catalog=catalog)
    if not vlm.does_vision and not object_hint:
        raise VLMInputError(f"--object: backend {vlm.name!r} does no vision and needs the object's label, "
                            "e.g. --object 'paper cup'")
    defaults = GraspContext()
    context = GraspContext(
        object_hint=object_hint,
        force_range_g=tuple(force_range) if force_range else defaults.force_range_g,
        fallback_force_g=defaults.fallback_force_g if fallback_force is None else fallback_force,
    )
    results = []
    for _ in range(repeat):
        start = time.perf_counter()
        try:
            estimate = ask_with_fallback(vlm, rgb, context) if use_fallback else vlm.ask(rgb, context)
        except VLMError as exc:
            raise type(exc)(f"{exc} (failed after {time.perf_counter() - start:.3f} s)") from None
        results.append(estimate)
        if not as_json:
            tag = " FALLBACK" if estimate.fallback else ""
            click.echo(f"{estimate.category}: {estimate.force_g:g} g  confidence {estimate.confidence:.2f}  "
                       f"latency {estimate.latency_s:.3f} s  [{vlm.name}]{tag}")
            if estimate.note:
                click.echo(f"  note: {estimate.note}")
    if as_json:
        rows = [{"backend": vlm.name, **e.as_json()} for e in results]
        echo_json(rows[0] if repeat == 1 else rows)


@vlm_group.command("backends")
@click.option("--json", "as_json", is_flag=True, help="Machine-readable output.")
def vlm_backends(as_json) -> None:
    """List the VLM backends with their origin and effective options (* = the default)."""
    from dextele.plugins import get_registry
    from dextele.vlm.config import backend_name, make_backend

    registry = get_registry()
    chosen = backend_name()
    rows = []
    for name in registry.names("vlm_backend"):
        info = registry.get("vlm_backend", name)
        cls = info.value
        rows.append({
            "name": name, "default": name == chosen, "origin": info.origin, "vision": cls.does_vision,
            "summary": (cls.__doc__ or "").strip().splitlines()[0] if cls.__doc__ else "",
            "options": make_backend(name).options.model_dump(),
        })
    if as_json:
        echo_json(rows)
        return
    for row in rows:
        mark = "*" if row["default"] else " "
        vision = "vision" if row["vision"] else "NO VISION"
        click.echo(f"{mark} {row['name']:<10} {vision:<10} {row['origin']:<10} {row['summary']}")
        opts = ", ".join(f"{k}={v}" for k, v in row["options"].items())
        click.echo(f"    {opts}")
