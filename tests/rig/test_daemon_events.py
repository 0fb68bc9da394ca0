"""The SSE fan-out: publishers never block, a slow client is cut off (and can resume from
the history), a reconnecting client misses nothing; the token and bind checks."""

import asyncio
import json
import threading

import pytest
from typer.testing import CliRunner

from rig.cli import app
from rig.daemon.auth import check_bind, resolve_token, token_matches
from rig.daemon.events import EventHub, Published, sse_stream
from rig.errors import BadInput


def frames(text: str) -> list[tuple[str | None, dict]]:
    out = []
    for block in text.strip().split("\n\n"):
        fields = dict(line.split(": ", 1) for line in block.splitlines() if ": " in line)
        if "data" in fields:
            out.append((fields.get("event"), json.loads(fields["data"])))
    return out


def test_an_event_is_one_sse_frame_with_its_sequence_number():
    text = Published(7, "progress", {"k": 3, "n": 24, "pose": "C03"}).sse()
    assert text == 'id: 7\nevent: progress\ndata: {"k":3,"n":24,"pose":"C03"}\n\n'


def test_a_slow_client_is_cut_off_while_the_others_get_everything():
    async def main():
        hub = EventHub(queue_size=4)
        slow, _, _ = hub.subscribe()
        fast, _, _ = hub.subscribe()
        got, read = [], threading.Semaphore(0)

        async def read_fast():
            while True:
                try:
                    event = await fast.next(1.0)
                except StopAsyncIteration:
                    return
                got.append(event.seq)
                read.release()

        def publish():  # the runner's pace: the fast client keeps up, the slow one reads nothing
            for k in range(1, 21):
                hub.publish("progress", {"k": k})
                assert read.acquire(timeout=5.0)

        reader = asyncio.create_task(read_fast())
        publisher = threading.Thread(target=publish)
        publisher.start()
        await asyncio.to_thread(publisher.join, 5.0)
        assert not publisher.is_alive()  # publishing never waited for the slow client
        await asyncio.sleep(0.05)  # let the loop deliver what the thread handed over
        slow_seqs = []
        with pytest.raises(StopAsyncIteration):
            while True:
                slow_seqs.append((await slow.next(1.0)).seq)
        assert slow.overflowed and slow_seqs == [1, 2, 3, 4]
        slow.close()
        hub.close()
        await reader
        assert got == list(range(1, 21))
        assert hub.overflows == 1 and hub.subscribers == 0
        # the slow client reconnects from where it was cut off: nothing is lost
        _, backlog, last = hub.subscribe(last_seen=4)
        assert [e.seq for e in backlog] == list(range(5, 21)) and last == 20

    asyncio.run(main())


def test_the_stream_resumes_after_last_event_id_then_says_the_state_then_keeps_alive():
    async def main():
        hub = EventHub()
        for k in range(1, 4):
            hub.publish("progress", {"k": k})
        chunks = []
        stream = sse_stream(hub, lambda: {"state": "running"}, last_seen=1, keepalive_s=0.05)
        async for chunk in stream:
            chunks.append(chunk)
            if chunk.startswith(": keep-alive"):
                hub.publish("run_ended", {"status": "pass"})
            if "run_ended" in chunk:
                hub.close()
        text = "".join(chunks)
        assert text.startswith("retry: ")
        assert frames(text) == [
            ("progress", {"k": 2}), ("progress", {"k": 3}), ("status", {"state": "running"}),
            ("run_ended", {"status": "pass"}),
        ]
        assert "id: 3\nevent: status" in text  # the snapshot is as of the last event
        assert ": keep-alive\n\n" in text

    asyncio.run(main())


def test_closing_the_hub_ends_every_stream_and_later_ones_at_once():
    async def main():
        hub = EventHub()
        sub, _, _ = hub.subscribe()
        hub.close()
        with pytest.raises(StopAsyncIteration):
            await sub.next(1.0)
        late = [c async for c in sse_stream(hub, lambda: {"state": "stopping"}, None, 1.0)]
        assert frames("".join(late)) == [("status", {"state": "stopping"})]

    asyncio.run(main())


# ---------------------------------------------------------------------- token, bind


def test_the_token_comes_from_rig_token_first_and_must_be_long_enough():
    assert resolve_token(None, {}) is None
    assert resolve_token("config-token-0123456789", {}) == "config-token-0123456789"
    assert resolve_token("config-token-0123456789", {"RIG_TOKEN": "env-token-0123456789"}) \
        == "env-token-0123456789"
    assert resolve_token("config-token-0123456789", {"RIG_TOKEN": ""}) == "config-token-0123456789"
    with pytest.raises(BadInput, match=r"\[daemon\] token: a token needs at least 16"):
        resolve_token("short", {})
    with pytest.raises(BadInput, match="RIG_TOKEN"):
        resolve_token(None, {"RIG_TOKEN": " padded-token-0123456789 "})


def test_token_comparison():
    assert token_matches("secret-token-0123456789", "secret-token-0123456789")
    assert not token_matches("secret-token-012345678", "secret-token-0123456789")
    assert not token_matches(None, "secret-token-0123456789")
    assert not token_matches("sécret-token-0123456789", "secret-token-0123456789")


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.0.2", "::1", "localhost"])
def test_loopback_needs_no_token(host):
    check_bind(host, None)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.20", "station-7.line"])
def test_anything_else_needs_a_token(host):
    with pytest.raises(BadInput, match=f"refusing to listen on {host} without a token"):
        check_bind(host, None)
    check_bind(host, "a-long-enough-token-0123")


def test_rig_serve_refuses_a_network_bind_without_a_token(tmp_path, monkeypatch):
    monkeypatch.delenv("RIG_TOKEN", raising=False)
    station = tmp_path / "station.toml"
    station.write_text(f'records_dir = "{tmp_path / "records"}"\n')
    result = CliRunner().invoke(app, ["serve", "--station", str(station), "--host", "0.0.0.0"])
    assert result.exit_code == 2
    assert "refusing to listen on 0.0.0.0 without a token" in result.output
    assert not (tmp_path / "records").exists()  # refused before it touched the station
