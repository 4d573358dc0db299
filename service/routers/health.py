"""Liveness, readiness (database and broker reachable) and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse, PlainTextResponse

from service.deps import ExecutorDep, StoreDep
from service.schemas import Health

router = APIRouter(tags=["health"])
DURATION_BUCKETS = (0.1, 0.5, 1, 5, 10, 30, 60, 300, 900, 3600, 4 * 3600)


@router.get("/healthz", response_model=Health)
def healthz() -> Health:
    return Health(status="ok")


@router.get("/readyz", response_model=Health, responses={503: {"description": "not ready"}})
def readyz(store: StoreDep, executor: ExecutorDep) -> JSONResponse:
    checks: dict[str, str] = {}
    for name, probe in (("database", store.ping), ("broker", executor.ping)):
        try:
            probe()
            checks[name] = "ok"
        except Exception as exc:
            checks[name] = f"unreachable: {type(exc).__name__}"
    ok = all(v == "ok" for v in checks.values())
    if ok:
        return JSONResponse({"status": "ok", "checks": checks})
    return JSONResponse(
        {
            "type": "about:blank",
            "title": "Service Unavailable",
            "status": 503,
            "detail": "; ".join(f"{k} {v}" for k, v in checks.items() if v != "ok"),
            "checks": checks,
        },
        status_code=503,
        media_type="application/problem+json",
    )


@router.get("/metrics", response_class=PlainTextResponse)
def metrics(store: StoreDep, executor: ExecutorDep) -> PlainTextResponse:
    """Prometheus text format: jobs by state, job durations, queue depth."""
    lines = ["# HELP tomoseg_jobs Jobs by state.", "# TYPE tomoseg_jobs gauge"]
    for state, count in store.counts_by_state().items():
        lines.append(f'tomoseg_jobs{{state="{state}"}} {count}')
    durations = store.durations()
    lines += [
        "# HELP tomoseg_job_duration_seconds Run time of finished jobs.",
        "# TYPE tomoseg_job_duration_seconds histogram",
    ]
    for bound in DURATION_BUCKETS:
        lines.append(
            f'tomoseg_job_duration_seconds_bucket{{le="{bound}"}} {sum(d <= bound for d in durations)}'
        )
    lines.append(f'tomoseg_job_duration_seconds_bucket{{le="+Inf"}} {len(durations)}')
    lines.append(f"tomoseg_job_duration_seconds_sum {sum(durations):.6f}")
    lines.append(f"tomoseg_job_duration_seconds_count {len(durations)}")
    lines += [
        "# HELP tomoseg_queue_depth Messages waiting per queue.",
        "# TYPE tomoseg_queue_depth gauge",
    ]
    try:
        for queue, depth in executor.queue_depth().items():
            lines.append(f'tomoseg_queue_depth{{queue="{queue}"}} {depth}')
    except Exception:
        lines.append("# queue depth unavailable: broker unreachable")
    return PlainTextResponse("\n".join(lines) + "\n", media_type="text/plain; version=0.0.4")
