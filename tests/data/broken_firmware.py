"""The reference controller with one deliberate contract violation, for tests of ``hrg-run conformance``.

    python tests/data/broken_firmware.py BREAK [hrg-controller options]

BREAK: ``fyc_sign`` (the sign of the Fyc component flipped), ``no_echo`` (CounterEcho = Counter + 1),
``resend_new`` (a re-sent pickoff answered with a new control step instead of the cached command),
``no_crc_check`` (pickoff frames taken whatever their E2E check says).
"""

import sys

from hrg_controller import cli, node
from hrg_wire import conventions

BREAKS = ("fyc_sign", "no_echo", "resend_new", "no_crc_check")


def main() -> int:
    if len(sys.argv) < 2 or sys.argv[1] not in BREAKS:
        print(f"usage: broken_firmware.py {{{','.join(BREAKS)}}} [hrg-controller options]", file=sys.stderr)
        return 2
    what = sys.argv.pop(1)
    if what == "fyc_sign":
        forces_xy = conventions.forces_xy

        def wrong(theta, f_as, f_qc, f_qs):
            fxc, fxs, fyc, fys = forces_xy(theta, f_as, f_qc, f_qs)
            return fxc, fxs, -fyc, fys
        conventions.forces_xy = wrong
    elif what == "no_echo":
        on_pickoff = node.ControllerNode._on_pickoff

        def shifted(self, msg):
            encode = self.contract.forcer.encode

            def enc(values, timestamp=0.0):
                return encode({**values, "CounterEcho": (values["CounterEcho"] + 1) % 65536}, timestamp)
            self.contract.forcer.encode = enc
            try:
                return on_pickoff(self, msg)
            finally:
                self.contract.forcer.encode = encode
        node.ControllerNode._on_pickoff = shifted
    elif what == "resend_new":
        on_pickoff = node.ControllerNode._on_pickoff

        def step_again(self, msg):
            # a re-sent pickoff (its Counter the last one taken) taken as a new sample: a new control step
            if self.last_counter is not None:
                counter = int(self.contract.pickoff.decode(msg)["Counter"])
                if counter == self.last_counter:
                    self.last_counter = counter - 1
            return on_pickoff(self, msg)
        node.ControllerNode._on_pickoff = step_again
    else:
        from hrg_wire import e2e
        e2e.Receiver.fresh = lambda self, data, status: True
    return cli.main()


if __name__ == "__main__":
    sys.exit(main())
