"""Settings every test shares."""
import os
import signal
import tempfile

import pytest
import torch

# Every test runs with this many torch threads (MSM_TEST_THREADS, default 1): the tests use
# tiny tensors, where threads cost more than they save, and a test's thread count (so its
# float reduction order) does not depend on which files were collected with it.
THREADS = int(os.environ.get("MSM_TEST_THREADS", "1"))

# Caches the code writes under the datasets root (generated sets, the physics generator's
# V-HACD parts) go to a temporary folder, not ./datasets of the checkout the tests run in.
os.environ.setdefault("MSM_DATASETS", tempfile.mkdtemp(prefix="msm_test_datasets_"))

# A shell starts background jobs (`cmd &`, nohup) with Ctrl-C ignored, and Python keeps it
# ignored (and so do the subprocesses it starts): the tests of Ctrl-C handling need Python's own.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(autouse=True)
def torch_threads():
    """The torch thread count of the test (restored after it)."""
    before = torch.get_num_threads()
    torch.set_num_threads(THREADS)
    yield THREADS
    torch.set_num_threads(before)
