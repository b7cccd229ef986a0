"""`sapcu upsample-scan DATASET -o FOLDER --engine ray`: the dataset job on Ray actors.

Each actor is a `pipeline.app.scan_worker.ScanUpsampler` (the model loaded once per worker); the
driver reads the scans (a bag is one stream), hands each to an actor through Ray's object store,
and writes every result itself through the same ScanWriter as the local engine, so the files do
not depend on the engine and a remote cluster needs no shared file system. An actor that
reserves a GPU (--gpus-per-worker, or automatically when the cluster has one per worker) sees
it as CUDA and runs its networks there (device "auto").

Ray is an optional extra (`pip install '.[ray]'`, ~250 MB installed): the streaming product does
not need it, so the core install stays without it.
"""

from __future__ import annotations

import logging
import time

from pipeline.errors import InputError

IN_FLIGHT_PER_WORKER = 2  # scans queued on an actor: one running, one arriving
START_TIMEOUT_S = 300.0  # seconds the actors get to be placed and load the model

log = logging.getLogger("sapcu.ray")


def _ray():
    try:
        import ray
    except ModuleNotFoundError:
        raise InputError(
            "--engine ray needs Ray: pip install 'sapcu[ray]' (in a checkout: pip install '.[ray]')"
        ) from None
    return ray


def plan_workers(resources: dict, n_todo: int, workers: int, cpus_per_worker: float, gpus_per_worker: float):
    """(actors, GPUs per actor) for a cluster's resources ({"CPU": n, "GPU": m, ...}).

    workers 0 = one per GPU when the cluster has GPUs, else one per cpus_per_worker CPUs; never
    more than the scans to do. gpus_per_worker -1 = 1 when there is a GPU for every actor, an
    equal share when fewer, 0 without GPUs.
    """
    gpus, cpus = float(resources.get("GPU", 0)), float(resources.get("CPU", 1))
    if not workers:
        workers = int(gpus) if gpus >= 1 else max(1, int(cpus // cpus_per_worker))
    workers = max(1, min(workers, n_todo))
    if gpus_per_worker < 0:
        gpus_per_worker = 0.0 if gpus <= 0 else min(1.0, gpus / workers)
    return workers, gpus_per_worker


def check_address(address: str, timeout_s: float = 5.0) -> None:
    """Fail in seconds, not Ray's minutes of retries, when HOST:PORT (or ray://HOST:PORT) of a
    cluster does not accept a TCP connection. "auto" (the address of `ray start` on this
    machine) is left to Ray."""
    import socket

    if not address or address == "auto":
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise InputError(f"--address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise InputError(f"--address {address}: no Ray cluster answers there ({exc.strerror or exc})") from None


def run_on_ray(scans, n_todo: int, cfg, opts, finish) -> dict:
    """Upsample scans ((index, points (N, 4) float32 | None, rings (N,) | None, error | None)
    tuples, `dataset_job.iter_scans`) on Ray actors,
    calling finish(result) in the driver for each (results in completion order).

    Returns what the manifest records about the run: workers, GPUs each, their devices.
    """
    if n_todo == 0:
        return {"workers": 0, "devices": []}
    ray = _ray()
    from pipeline.app.scan_worker import ScanUpsampler, read_error

    t0 = time.perf_counter()
    started = not ray.is_initialized()
    if started:
        check_address(opts.address)
        kw = dict(logging_level=logging.WARNING, log_to_driver=False, configure_logging=False)
        try:
            if opts.address:
                ray.init(address=opts.address, **kw)
            else:
                ray.init(include_dashboard=False, **kw)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = opts.address or "a local Ray"
            raise InputError(
                f"cannot start or reach {where}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
            ) from None
    try:
        resources = ray.cluster_resources()
        workers, gpw = plan_workers(resources, n_todo, opts.workers, opts.cpus_per_worker, opts.gpus_per_worker)
        # numba's kernels get the actor's CPUs, as Ray gives torch (OMP_NUM_THREADS): not every core each
        threads = str(max(1, int(opts.threads or opts.cpus_per_worker)))
        actor_cls = ray.remote(
            num_cpus=opts.cpus_per_worker, num_gpus=gpw, runtime_env={"env_vars": {"NUMBA_NUM_THREADS": threads}}
        )(ScanUpsampler)
        actors = [actor_cls.remote(cfg, opts.model, opts.threads) for _ in range(workers)]
        probes = [a.device.remote() for a in actors]
        ready, _ = ray.wait(probes, num_returns=len(probes), timeout=START_TIMEOUT_S)
        if len(ready) < len(probes):
            raise InputError(
                f"Ray placed {len(ready)} of {workers} workers ({opts.cpus_per_worker:g} CPU, {gpw:g} GPU each) "
                f"in {START_TIMEOUT_S:.0f} s; the cluster has {dict((k, v) for k, v in resources.items() if k in ('CPU', 'GPU'))}"
            )
        devices = ray.get(probes)
        ready_s = time.perf_counter() - t0
        log.info("ray: %d worker(s) on %s", workers, ", ".join(devices))

        pending: dict = {}  # ObjectRef -> actor
        load = {i: 0 for i in range(workers)}
        for index, points, rings, error in scans:
            if error is not None:
                finish(read_error(index, error))
                continue
            while min(load.values()) >= IN_FLIGHT_PER_WORKER:
                _collect(ray, pending, load, finish)
            k = min(load, key=load.get)
            ref = actors[k].job.remote(index, points, rings)
            pending[ref] = k
            load[k] += 1
        while pending:
            _collect(ray, pending, load, finish)
        return {"workers": workers, "gpus_per_worker": gpw, "devices": devices, "seconds_start": ready_s}
    finally:
        if started:
            ray.shutdown()


def _collect(ray, pending: dict, load: dict, finish) -> None:
    """Wait for one result, hand it to finish, free its actor's slot."""
    done, _ = ray.wait(list(pending), num_returns=1)
    for ref in done:
        load[pending.pop(ref)] -= 1
        finish(ray.get(ref))
