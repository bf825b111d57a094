#!/usr/bin/env python3
"""Render the edge configurations of deploy/ for hosts outside docker compose (and the tests).

Only ports, addresses and file paths change; everything else is the repository's file.

    python deploy/render.py nginx --out /etc/cfnet-edge \\
        --http-upstream 10.0.0.11:8080 --http-upstream 10.0.0.12:8080 \\
        --grpc-upstream 10.0.0.11:50051 --grpc-upstream 10.0.0.12:50051 \\
        --listen 0.0.0.0:443 --mtls on --certs /etc/cfnet-edge/pki
    nginx -p /etc/cfnet-edge -c /etc/cfnet-edge/nginx.conf

    python deploy/render.py prometheus --out /etc/cfnet-prometheus \\
        --target 10.0.0.11:8080 --target 10.0.0.12:8080
    prometheus --config.file=/etc/cfnet-prometheus/prometheus.yml

nginx: ``${EDGE_*}`` placeholders are replaced like envsubst does in the nginx image (compose),
and a line whose placeholder is given several addresses is repeated once per address (one
``server`` line per instance). Prometheus: the ``cfnet`` job's service discovery is replaced by
static targets; the rules are copied beside the configuration.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import yaml

DEPLOY = Path(__file__).resolve().parent
NGINX_TEMPLATE = DEPLOY / "nginx" / "nginx.conf.template"
PROMETHEUS_CONFIG = DEPLOY / "prometheus" / "prometheus.yml"
PROMETHEUS_RULES = DEPLOY / "prometheus" / "rules"
SERVICE_JOB = "cfnet"

_PLACEHOLDER = re.compile(r"\$\{(EDGE_[A-Z0-9_]+)\}")

#: The placeholders of the nginx template and their values in the compose stack.
COMPOSE_NGINX_VALUES: dict[str, str] = {
    "EDGE_TLS_LISTEN": "8443",
    "EDGE_STATUS_LISTEN": "127.0.0.1:8081",
    "EDGE_HTTP_UPSTREAM": "cfnet:8080",
    "EDGE_GRPC_UPSTREAM": "cfnet:50051",
    "EDGE_RUN_DIR": "/var/cache/nginx",
    "EDGE_ACCESS_LOG": "/dev/stdout",
    "EDGE_ERROR_LOG": "/dev/stderr",
}


class RenderError(ValueError):
    """A template could not be rendered (a placeholder without a value, a bad value)."""


def placeholders(template: str) -> set[str]:
    """Names of the ``${EDGE_*}`` placeholders in ``template``."""
    return set(_PLACEHOLDER.findall(template))


def render_template(template: str, values: Mapping[str, str | Sequence[str]]) -> str:
    """Substitute ``${EDGE_*}``; a line whose one placeholder has several values repeats per value."""
    missing = placeholders(template) - set(values)
    if missing:
        raise RenderError(f"no value for {', '.join(sorted(missing))}")
    out: list[str] = []
    for line in template.splitlines(keepends=True):
        names = _PLACEHOLDER.findall(line)
        lists = [n for n in names if not isinstance(values[n], str)]
        if not lists:
            out.append(_PLACEHOLDER.sub(lambda m: str(values[m.group(1)]), line))
            continue
        if len(set(names)) != 1:
            raise RenderError(f"a repeated line may hold one placeholder only: {line.strip()!r}")
        items = list(values[lists[0]])
        if not items:
            raise RenderError(f"{lists[0]} needs at least one value")
        for item in items:
            if not item or any(c.isspace() or c in ";{}" for c in item):
                raise RenderError(f"bad value for {lists[0]}: {item!r}")
            out.append(_PLACEHOLDER.sub(item, line))
    return "".join(out)


def render_nginx(
    out_dir: Path,
    *,
    http_upstreams: Sequence[str],
    grpc_upstreams: Sequence[str],
    listen: str,
    status_listen: str,
    mtls: bool,
    certs: Path,
    run_dir: Path | None = None,
    access_log: str | None = None,
    error_log: str | None = None,
) -> Path:
    """Write ``out_dir/nginx.conf``, ``client-auth.conf`` and ``certs`` (a link); return the conf."""
    out_dir.mkdir(parents=True, exist_ok=True)
    run = run_dir if run_dir is not None else out_dir / "run"
    run.mkdir(parents=True, exist_ok=True)
    values: dict[str, str | Sequence[str]] = {
        "EDGE_TLS_LISTEN": listen,
        "EDGE_STATUS_LISTEN": status_listen,
        "EDGE_HTTP_UPSTREAM": list(http_upstreams),
        "EDGE_GRPC_UPSTREAM": list(grpc_upstreams),
        "EDGE_RUN_DIR": str(run),
        "EDGE_ACCESS_LOG": access_log if access_log is not None else str(out_dir / "access.log"),
        "EDGE_ERROR_LOG": error_log if error_log is not None else str(out_dir / "error.log"),
    }
    conf = out_dir / "nginx.conf"
    conf.write_text(render_template(NGINX_TEMPLATE.read_text(), values))
    shutil.copyfile(DEPLOY / "nginx" / f"client-auth-{'on' if mtls else 'off'}.conf", out_dir / "client-auth.conf")
    link = out_dir / "certs"
    if link.resolve() != certs.resolve():
        if link.is_symlink() or link.is_file():
            link.unlink()
        elif link.is_dir():
            shutil.rmtree(link)
        link.symlink_to(certs.resolve(), target_is_directory=True)
    return conf


def render_prometheus(
    out_dir: Path, targets: Sequence[str], self_address: str | None = None, config: Path = PROMETHEUS_CONFIG
) -> Path:
    """Write ``out_dir/prometheus.yml`` (the ``cfnet`` job on static ``targets``) and ``rules/``.

    ``self_address``: where this Prometheus listens, for its own ``prometheus`` job.
    """
    if not targets:
        raise RenderError("at least one target is needed")
    data = yaml.safe_load(config.read_text())
    jobs = [job for job in data.get("scrape_configs", []) if job.get("job_name") == SERVICE_JOB]
    if len(jobs) != 1:
        raise RenderError(f"{config} has no single {SERVICE_JOB!r} job")
    job = jobs[0]
    for key in [k for k in job if k.endswith("_sd_configs") or k == "static_configs"]:
        del job[key]
    job["static_configs"] = [{"targets": list(targets)}]
    if self_address is not None:
        for other in data["scrape_configs"]:
            if other.get("job_name") == "prometheus":
                other["static_configs"] = [{"targets": [self_address]}]
    out_dir.mkdir(parents=True, exist_ok=True)
    rules = out_dir / "rules"
    if rules.exists():
        shutil.rmtree(rules)
    shutil.copytree(PROMETHEUS_RULES, rules)
    out = out_dir / "prometheus.yml"
    out.write_text(
        f"# Rendered from {config.name} by deploy/render.py: static targets for the {SERVICE_JOB} job.\n"
        + yaml.safe_dump(data, sort_keys=False)
    )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="deploy/render.py", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="what", required=True)
    ngx = sub.add_parser("nginx", help="nginx.conf for instances at fixed addresses")
    ngx.add_argument("--out", type=Path, required=True, help="folder to write nginx.conf and client-auth.conf into")
    ngx.add_argument("--http-upstream", action="append", required=True, help="HOST:PORT of a service's HTTP port")
    ngx.add_argument("--grpc-upstream", action="append", required=True, help="HOST:PORT of a service's gRPC port")
    ngx.add_argument("--listen", default="443", help="TLS listen address or port (default 443)")
    ngx.add_argument("--status-listen", default="127.0.0.1:8081", help="local status address (default 127.0.0.1:8081)")
    ngx.add_argument("--mtls", choices=["on", "off"], default="on", help="mutual TLS (default on)")
    ngx.add_argument("--certs", type=Path, required=True, help="folder with server.crt, server.key, ca.crt")
    ngx.add_argument("--run-dir", type=Path, help="pid file and temp folders (default OUT/run)")
    ngx.add_argument("--access-log", help="access log path (default OUT/access.log)")
    ngx.add_argument("--error-log", help="error log path or stderr (default OUT/error.log)")
    prom = sub.add_parser("prometheus", help="prometheus.yml scraping instances at fixed addresses")
    prom.add_argument("--out", type=Path, required=True, help="folder to write prometheus.yml and rules/ into")
    prom.add_argument("--target", action="append", required=True, help="HOST:PORT of a service's HTTP port")
    prom.add_argument("--self-address", help="HOST:PORT this Prometheus listens on (default localhost:9090)")
    args = parser.parse_args(argv)
    try:
        if args.what == "nginx":
            path = render_nginx(
                args.out,
                http_upstreams=args.http_upstream,
                grpc_upstreams=args.grpc_upstream,
                listen=args.listen,
                status_listen=args.status_listen,
                mtls=args.mtls == "on",
                certs=args.certs,
                run_dir=args.run_dir,
                access_log=args.access_log,
                error_log=args.error_log,
            )
        else:
            path = render_prometheus(args.out, args.target, args.self_address)
    except (RenderError, OSError) as exc:
        sys.stderr.write(f"render: {exc}\n")
        return 1
    sys.stdout.write(os.fspath(path) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
