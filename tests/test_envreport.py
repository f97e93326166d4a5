from __future__ import annotations

import os

import torch

from selfgeom.envreport import collect_env


def test_env_report_describes_this_machine() -> None:
    rep = collect_env()
    assert rep.cpu_count == (os.cpu_count() or 1)
    assert rep.packages["torch"] is not None and rep.packages["torch"].split("+")[0] == torch.__version__.split("+")[0]
    assert rep.cuda_available == torch.cuda.is_available()
    keys = dict(rep.rows())
    assert keys["python"] == rep.python
