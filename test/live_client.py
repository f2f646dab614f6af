"""A Foxglove WebSocket client for the tests, written from the protocol, not from the SDK.

It speaks the JSON/binary protocol of ``foxglove.websocket.v1`` (serverInfo, advertise,
subscribe, binary message data with opcode 1, getParameters, setParameters,
parameterValues, status) with the ``websockets`` library. The Foxglove SDK's server (0.30)
negotiates that protocol under its newer subprotocol name ``foxglove.sdk.v1``; the client
offers both names, as the Foxglove app does.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections import defaultdict

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

SUBPROTOCOLS = ['foxglove.sdk.v1', 'foxglove.websocket.v1']
MESSAGE_DATA = 0x01
TIME = 0x02


class FoxgloveClient:
    def __init__(self, url: str, timeout: float = 30.0) -> None:
        self._cm = connect(url, subprotocols=SUBPROTOCOLS, max_size=None,
                           open_timeout=timeout, compression=None)
        self.ws = self._cm.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.cond = threading.Condition()
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}          # channel id -> advertised channel
        self.subs: dict[int, int] = {}               # subscription id -> channel id
        self.messages: dict[str, list] = defaultdict(list)   # topic -> [(log_time, bytes)]
        self.statuses: list[dict] = []
        self.replies: dict[str, dict] = {}           # request id -> parameterValues
        self.updates: list[dict] = []                # parameterValues without an id
        self.server_times: list[int] = []
        self.closed = False
        self._next_sub = 1
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        try:
            for frame in self.ws:
                with self.cond:
                    if isinstance(frame, bytes):
                        self._binary(frame)
                    else:
                        self._text(json.loads(frame))
                    self.cond.notify_all()
        except ConnectionClosed:
            pass
        finally:
            with self.cond:
                self.closed = True
                self.cond.notify_all()

    def _text(self, msg: dict) -> None:
        op = msg.get('op')
        if op == 'serverInfo':
            self.server_info = msg
        elif op == 'advertise':
            for ch in msg['channels']:
                self.channels[ch['id']] = ch
        elif op == 'unadvertise':
            for cid in msg['channelIds']:
                self.channels.pop(cid, None)
        elif op == 'status':
            self.statuses.append(msg)
        elif op == 'parameterValues':
            if msg.get('id'):
                self.replies[msg['id']] = msg
            else:
                self.updates.append(msg)

    def _binary(self, frame: bytes) -> None:
        if frame[0] == MESSAGE_DATA:
            sub, log_time = struct.unpack_from('<IQ', frame, 1)
            cid = self.subs.get(sub)
            if cid is not None and cid in self.channels:
                self.messages[self.channels[cid]['topic']].append((log_time, frame[13:]))
        elif frame[0] == TIME:
            self.server_times.append(struct.unpack_from('<Q', frame, 1)[0])

    # -- requests -----------------------------------------------------------------------------
    def send(self, msg: dict) -> None:
        self.ws.send(json.dumps(msg))

    def wait(self, pred, timeout: float, what: str):
        end = time.monotonic() + timeout
        with self.cond:
            while True:
                got = pred()
                if got:
                    return got
                left = end - time.monotonic()
                if left <= 0 or self.closed:
                    raise AssertionError(f'timed out after {timeout:g} s waiting for {what}'
                                         + (' (connection closed)' if self.closed else ''))
                self.cond.wait(min(left, 0.5))

    def channel(self, topic: str) -> dict:
        return self.wait(lambda: next((c for c in self.channels.values()
                                       if c['topic'] == topic), None), 30.0,
                         f'channel {topic}')

    def subscribe(self, topics) -> None:
        subs = []
        for t in topics:
            ch = self.channel(t)
            sid = self._next_sub
            self._next_sub += 1
            with self.cond:
                self.subs[sid] = ch['id']
            subs.append({'id': sid, 'channelId': ch['id']})
        self.send({'op': 'subscribe', 'subscriptions': subs})

    def count(self, topic: str) -> int:
        with self.cond:
            return len(self.messages[topic])

    def request(self, op: str, rid: str, timeout: float = 30.0, **fields) -> dict:
        self.send({'op': op, 'id': rid, **fields})
        return self.wait(lambda: self.replies.get(rid), timeout, f'the reply to {op} {rid}')

    def get_parameters(self, names, rid: str) -> dict:
        reply = self.request('getParameters', rid, parameterNames=list(names))
        return {p['name']: p.get('value') for p in reply['parameters']}

    def set_parameters(self, values: dict, rid: str) -> dict:
        reply = self.request('setParameters', rid, parameters=[
            {'name': k, 'value': v} for k, v in values.items()])
        return {p['name']: p.get('value') for p in reply['parameters']}

    def close(self) -> None:
        self._cm.__exit__(None, None, None)
        self._thread.join(10.0)
