"""The role contracts as pytest suites, for any back end (ours, yours, the twin's).

Every back end of a role passes the same suite: subclass the role's class in a test module of
your own project (the name starting with ``Test`` so pytest collects it), give it an
``instrument`` fixture that yields a connected back end, and override the hooks the back end can
honour (``inject_fault``; the tracker's ``true_positions``)::

    from drivers.conformance.radiometer import RadiometerConformance

    class TestMyRadiometer(RadiometerConformance):
        @pytest.fixture
        def instrument(self): ...

======================  ===========================================================
``radiometer``          :class:`~drivers.conformance.radiometer.RadiometerConformance`
``robot``               :class:`~drivers.conformance.robot.RobotConformance`
``stage``               :class:`~drivers.conformance.stage.StageConformance`
``tracker``             :class:`~drivers.conformance.tracker.TrackerConformance`
======================  ===========================================================

The suites need pytest (the ``test`` extra); importing :mod:`drivers` does not import them.
Worked example with its pyvisa-sim file: ``bsdf_instrument/docs/drivers.md``.
"""

import pytest

# the suites' asserts are pytest's (values shown on failure) in the projects that import them
pytest.register_assert_rewrite(*(f"{__name__}.{role}"
                                 for role in ("radiometer", "robot", "stage", "tracker")))
