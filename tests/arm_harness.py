"""A driver whose cyclic server is bound but not running: datagrams go straight into ``handle``."""

import socket


class Harness:
    """A driver whose server is bound but not running: datagrams are injected straight into ``handle``."""

    def __init__(self, arm):
        self.arm = arm
        arm.server.open()
        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sink.bind(("127.0.0.1", 0))
        self.sink.setblocking(False)
        self.addr = self.sink.getsockname()
        self.t = 1_000_000_000

    def feed(self, data: bytes):
        srv = self.arm.server
        n = min(len(data), len(srv._buf))
        srv._buf[:n] = data[:n]
        self.t += 1_000_000
        before = srv.counters.received + srv.counters.malformed
        srv.handle(len(data) if len(data) < len(srv._buf) else len(srv._buf), self.addr, self.t)
        assert srv.counters.received + srv.counters.malformed == before + 1
        assert srv.counters.handler_errors == 0
        try:
            while True:
                self.sink.recv(4096)
        except BlockingIOError:
            pass

    def close(self):
        self.arm.server.close()
        self.sink.close()
