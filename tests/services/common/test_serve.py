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
        assert seen == {"host": "127.0.0.1", "port": 8123, "log_level": "info", "threads": 1}
        assert ServiceSettings().torch_threads == 1
        # The objects of the imports are frozen out of the collector (no full-collection stalls).
        assert gc.get_freeze_count() > 10_000
    finally:
        gc.unfreeze()
        torch.set_num_threads(before)
