import pytest

from ucap.embodiments import PAPER_AGENTS


@pytest.fixture(params=PAPER_AGENTS, ids=lambda a: f"agent{a}")
def paper_agent(request):
    return request.param


@pytest.fixture(autouse=True, scope="session")
def _private_embedding_cache(tmp_path_factory):
    """Keep the tests' instruction-embedding cache out of the user's home directory."""
    import os

    previous = os.environ.get("UCAP_CACHE_DIR")
    os.environ["UCAP_CACHE_DIR"] = str(tmp_path_factory.mktemp("ucap-cache"))
    yield
    if previous is None:
        os.environ.pop("UCAP_CACHE_DIR", None)
    else:
        os.environ["UCAP_CACHE_DIR"] = previous
