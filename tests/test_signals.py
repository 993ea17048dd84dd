import signal
import threading

from dexsac.signals import handlers


def test_handlers_are_set_for_the_block_and_the_previous_ones_restored():
    def mine(signum, frame):
        pass

    before, before_int = signal.getsignal(signal.SIGTERM), signal.getsignal(signal.SIGINT)
    with handlers({signal.SIGTERM: mine, signal.SIGINT: signal.SIG_IGN}):
        assert signal.getsignal(signal.SIGTERM) is mine
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN
    assert signal.getsignal(signal.SIGTERM) == before
    assert signal.getsignal(signal.SIGINT) == before_int


def test_handlers_restore_after_an_exception():
    before = signal.getsignal(signal.SIGTERM)
    try:
        with handlers({signal.SIGTERM: signal.SIG_IGN}):
            raise RuntimeError
    except RuntimeError:
        pass
    assert signal.getsignal(signal.SIGTERM) == before


def test_handlers_change_nothing_outside_the_main_thread():
    seen, errors = [], []

    def body():
        try:
            with handlers({signal.SIGTERM: signal.SIG_IGN}):
                seen.append(signal.getsignal(signal.SIGTERM))
        except Exception as exc:  # signal.signal would raise ValueError here
            errors.append(exc)

    before = signal.getsignal(signal.SIGTERM)
    thread = threading.Thread(target=body)
    thread.start()
    thread.join()
    assert errors == [] and seen == [before]
