"""Host-side analysis: what an engineer computes on the bench PC, not what the board runs.

* :mod:`~vimu.analysis.simulation`: the board's own code (:class:`vimu.firmware_sim.node.Node`) in virtual time,
  offline (SIL); :mod:`~vimu.analysis.batch`: N filters at once (Monte Carlo);
* :mod:`~vimu.analysis.calibration`: the temperature-compensation and magnetometer fits (``vimu calibrate``);
* :mod:`~vimu.analysis.observability`: which attitude axes a sensor setup observes along a motion (thesis 2.4);
* :mod:`~vimu.analysis.hil_report`: a HIL recording's roll error, latency and plot (``vimu hil``);
* :mod:`~vimu.analysis.telemetry_import`: any IMU log in CSV as vimu telemetry (``vimu telemetry import``).

It stands on :mod:`vimu.firmware_sim` and :mod:`vimu.dbc`; the in-the-loop harness (:mod:`vimu.hil`) and the command
line (:mod:`vimu.tools`) stand on it.
"""
