import gc

import torch

from services.common import cli
from services.common.settings import ServiceSettings


def test_serve_sets_the_service_processes_torch_threads(monkeypatch):
    seen = {}
    monkeypatch.setattr(cli.uvicorn, "run", lambda app, **kw: seen.update(kw, threads=torch.get_num_threads()))
    before = torch.get_num_threads()
    try:
        cli.serve(object(), ServiceSettings(port=8123, torch_threads=1))
        # WebSocket messages (/streams/ws) are bounded like bodies: max_body_bytes, 64 MiB by default.
        assert seen == {"host": "127.0.0.1", "port": 8123, "log_level": "info", "ws_max_size": 64 * 2**20, "threads": 1}
        assert ServiceSettings().torch_threads == 1
        # The objects of the imports are frozen out of the collector (no full-collection stalls).
        assert gc.get_freeze_count() > 10_000
    finally:
        gc.unfreeze()
        torch.set_num_threads(before)


def test_serve_freezes_what_warm_up_made_before_the_service_says_it_is_ready(monkeypatch):
    from types import SimpleNamespace

    from services.common.health import Readiness

    monkeypatch.setattr(cli.uvicorn, "run", lambda app, **kw: None)
    app = SimpleNamespace(state=SimpleNamespace(readiness=Readiness()))
    try:
        cli.serve(app, ServiceSettings())
        warm_up_objects = [[i] for i in range(1_000)]  # long-lived objects made during warm-up

        def collected() -> set[int]:
            # gc.get_objects() lists what the collector still walks; frozen objects are not in it.
            # (Not the freeze count: frozen objects that other tests' garbage frees leave it.)
            return {id(o) for o in gc.get_objects()}

        assert all(id(o) in collected() for o in warm_up_objects[:10])
        seen = []
        app.state.readiness.before_ready(lambda: seen.append(app.state.readiness.serving))
        app.state.readiness.set_ready("warmed up")
        walked = collected()
        assert not any(id(o) in walked for o in warm_up_objects) and seen == [False]  # frozen, then ready
        assert app.state.readiness.serving
        del warm_up_objects
    finally:
        gc.unfreeze()
