"""Where the read task's readings come from: one model per chip (the BMI160 with its low-pass, the BM1422
magnetometer, the GPS receiver, the ECU's wheel speeds) on the board (``board``), and the readings from the bus (PIL
inputs, the sensor board's frames, HIL's rig and GPS node: ``pil``, ``remote``, ``bus_inputs``), behind one
interface (``source.ReadingSource``)."""
