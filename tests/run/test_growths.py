"""The growth log of a shared template (mjxevo.run.growths): what a resume replays."""

from mjxevo.run import growths
from mjxevo.sim.templates.template import Template


class _Sim:
    """What the log reads and sets of a template backend's simulator (`TemplateHost`)."""

    def __init__(self):
        self.template = self._tight = None
        self.template_growths = 0
        self.grown_for = ["trees"]
        self.changed = 0

    def _template_changed(self):
        self.changed += 1

    def grow(self, n: int):  # what `TemplateHost.fit` does to these, n nodes in a chain
        self._tight = Template(tuple(range(-1, n - 1)), (2,) * n)
        self.template = Template(self._tight.parents, (3,) * n)
        self.template_growths += 1


def test_replay_gives_each_moment_its_template_and_record_logs_growths_only(tmp_path):
    """Catches a replay that applies a growth before its moment (a generation would run in a
    template it did not have then), one that rewinds a template already past the log, a
    record written where nothing grew (it would read as another history), a torn last line
    (a kill mid-append) that breaks the next read, and folders not merged."""
    folders = [tmp_path / "a", tmp_path / "b"]
    sim = _Sim()
    log = growths.GrowthLog(sim, folders)
    log.record((0, 0), 0)  # nothing grew
    assert growths.read(folders) == []
    sim.grow(2)
    log.record((0, 0), 0)
    log.record((1, 0), 1)  # nothing grew at step 1
    sim.grow(3)
    log.record((4, 1), 1)
    assert [(g.growths, g.at) for g in growths.read(folders)] == [(1, (0, 0)), (2, (4, 1))]
    with open(folders[0] / growths.LOG, "a") as fh:
        fh.write('{"growths": 3, "at": [9')  # torn by a kill
    (folders[1] / growths.LOG).write_text((folders[1] / growths.LOG).read_text().splitlines()[0] + "\n")  # b a record short
    assert [g.growths for g in growths.read(folders)] == [1, 2]

    fresh = _Sim()
    replay = growths.GrowthLog(fresh, folders)
    replay.replay((0, -1))
    assert fresh.template is None
    replay.replay((0, 0))
    assert fresh.template_growths == 1 and len(fresh.template.parents) == 2 and fresh.grown_for == [] and fresh.changed == 1
    replay.replay((4, 0))
    assert fresh.template_growths == 1  # growth 2 came beside step 4's rollout, not before it
    replay.replay((7, 0))
    assert fresh.template_growths == 2 and fresh.template == sim.template and fresh._tight == sim._tight
    fresh.grow(4)
    replay.replay((9, 0))
    assert fresh.template_growths == 3  # never rewound to the log


def test_a_growth_the_log_does_not_hold_cuts_the_log_there(tmp_path):
    """A history that leaves the log (a study extended since) keeps what came before the first
    growth that differs and replays no more.  Catches a log that keeps the old growths after it
    (a later resume would replay them into the new history)."""
    folders = [tmp_path / "a"]
    sim = _Sim()
    log = growths.GrowthLog(sim, folders)
    for at, n in (((0, 0), 2), ((3, 0), 3), ((6, 0), 4)):
        sim.grow(n)
        log.record(at, sim.template_growths - 1)
    other = _Sim()
    again = growths.GrowthLog(other, folders)
    again.replay((0, 0))
    other.grow(5)  # growth 2, otherwise than logged
    again.record((2, 0), 1)
    assert [(g.growths, g.at) for g in growths.read(folders)] == [(1, (0, 0)), (2, (2, 0))]
    assert again.diverged
    again.replay((9, 0))
    assert other.template_growths == 2
