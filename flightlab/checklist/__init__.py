"""The pre-flight checklist (``flightlab checklist``): every check with what it measured, its
threshold and a verdict, in one report (:mod:`flightlab.checklist.report`), run by
:func:`~flightlab.checklist.run.run_checklist`; the vehicles' checks are
:mod:`drivers.cf_checks`, the thresholds :mod:`flightlab.settings.checklist`."""
