"""The composed time step (parlbm.phases.TimeStep): pieces in slot order, and exchange-only
pieces joined to the exchanges just before them (one wait for the neighbours, not two)."""
from mpi4py import MPI

from parlbm.phases import Phase, Piece, TimeStep


class Exchange:
    def __init__(self, name, log):
        self.name, self.log = name, log

    def start(self):
        self.log.append(("start", self.name))

    def finish(self):
        self.log.append(("finish", self.name))


class Fake(Phase):
    def __init__(self, slots):
        self.slots = slots

    def pieces(self):
        return self.slots


def test_exchange_only_pieces_join_the_exchanges_before_them():
    log = []
    a, b, c = (Exchange(n, log) for n in "abc")

    def work(name):
        return lambda: log.append(("work", name))

    surface = Fake({"surface": [Piece("conv", work("mark"), (a,)), Piece("halo a+b", None, (b,))],
                    "lists": [Piece("lists", work("lists"))]})
    fluid = Fake({"halo": [Piece("walls", None, (c,))], "boundaries": [Piece("walls", work("walls"))]})
    step = TimeStep([fluid, surface])
    # slot order: surface, halo, lists, boundaries; b and c join a's wait
    assert step.exchange_points() == 1
    step.advance()
    assert log == [("work", "mark"), ("start", "a"), ("start", "b"), ("start", "c"),
                   ("finish", "a"), ("finish", "b"), ("finish", "c"), ("work", "lists"), ("work", "walls")]
    assert set(step.laps.seconds) == {"conv", "lists", "walls"}


def test_pieces_with_work_or_the_same_exchange_keep_their_own_wait():
    log = []
    a, b = Exchange("a", log), Exchange("b", log)
    ph = Fake({"surface": [Piece("one", lambda: log.append("w1"), (a,)),
                           Piece("two", lambda: log.append("w2"), (b,)),  # work between: its own wait
                           Piece("three", None, (b,))]})  # b again: not started twice
    step = TimeStep([ph])
    assert step.exchange_points() == 3
    step.advance()
    assert log == ["w1", ("start", "a"), ("finish", "a"), "w2", ("start", "b"), ("finish", "b"),
                   ("start", "b"), ("finish", "b")]


def test_free_surface_step_waits_five_times():
    """The dam break on two ranks: the population halo starts with the flags, mass and fill
    of the conversions (the lists after it), so a step waits at five exchanges, not six."""
    import os

    from parlbm.runner import Run
    from parlbm.scene import load_scene

    here = os.path.dirname(__file__)
    run = Run(load_scene(os.path.join(here, "scenes", "dambreak_small.toml")),
              MPI.COMM_SELF, None, progress=False)
    names = run.timestep.names()
    assert names.index("free surface: flag, mass, fill halo exchange") \
        < names.index("fluid: halo exchange, wall links") < names.index("free surface: runs and interface lists")
    assert run.timestep.exchange_points() == 5
