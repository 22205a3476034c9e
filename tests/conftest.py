import pytest

from ucap.embodiments import PAPER_AGENTS


@pytest.fixture(params=PAPER_AGENTS, ids=lambda a: f"agent{a}")
def paper_agent(request):
    return request.param
