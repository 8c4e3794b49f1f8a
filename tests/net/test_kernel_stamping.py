"""The first packets a process receives are stamped by the kernel on arrival, not when read.

Linux switches arrival stamping on from a kernel worker some time after the first socket on the
host asks for it; until then a TCP read carries no stamp and a UDP read is stamped when it is read.
Measured on this VM with nothing else asking: 149 of 300 first TCP reads unstamped, 16 of 20 first
datagrams stamped when read. Each case runs in a fresh interpreter, so no socket of the test process
keeps stamping on for it; another process on the host may (then the code before the fix passes too,
by luck, not by design)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

FIRST_READS = textwrap.dedent(
    """
    import socket, time
    from testbed.net.sockets import ANCILLARY_BYTES, enable_rx_stamps, parse_ancillary
    unstamped_tcp = late_udp = 0
    for _ in range(ROUNDS):
        server = socket.socket(); server.bind(("127.0.0.1", 0)); server.listen(1)
        sender = socket.create_connection(server.getsockname()); receiver, _ = server.accept()
        server.close()
        enable_rx_stamps(receiver)
        sender.sendall(b"x" * 200)
        _, anc, _, _ = receiver.recvmsg(4096, ANCILLARY_BYTES)
        unstamped_tcp += parse_ancillary(anc, -1)[0] == -1
        sender.close(); receiver.close()
        time.sleep(0.03)  # long enough for the kernel to switch stamping off again when nothing asks
    for _ in range(ROUNDS):
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        enable_rx_stamps(udp)
        udp.bind(("127.0.0.1", 0))
        udp.sendto(b"y", udp.getsockname())
        time.sleep(0.002)
        read_at = time.time_ns()
        _, anc, _, _ = udp.recvmsg(16, ANCILLARY_BYTES)
        late_udp += parse_ancillary(anc, -1)[0] >= read_at  # stamped by the read, not on arrival
        udp.close()
        time.sleep(0.03)
    print(unstamped_tcp, late_udp)
    """
)


def test_a_fresh_process_has_its_first_reads_stamped_on_arrival():
    script = FIRST_READS.replace("ROUNDS", "20")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.split() == ["0", "0"], f"of 20 first reads, TCP unstamped / UDP stamped when read: {out.stdout}"


def test_the_stamping_socket_is_held_once_and_takes_no_packet():
    script = textwrap.dedent(
        """
        import os, socket
        from testbed.net.sockets import keep_kernel_stamping

        def sockets():
            fds = {}
            for name in os.listdir("/proc/self/fd"):
                try:
                    fds[name] = os.readlink(f"/proc/self/fd/{name}")
                except OSError:  # the listing's own descriptor, gone
                    pass
            return {int(fd) for fd, target in fds.items() if target.startswith("socket:")}

        before = sockets()
        first = keep_kernel_stamping()
        held = sockets() - before
        assert keep_kernel_stamping() is first and sockets() - before == held
        assert len(held) == 1, held
        s = socket.socket(fileno=os.dup(held.pop()))
        assert s.getsockname()[1] == 0, s.getsockname()  # never bound: no port anyone can send to
        print(first)
        """
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
