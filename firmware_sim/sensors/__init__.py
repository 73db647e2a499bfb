"""One model per chip on the board (BMI160 now; magnetometer and GPS with the estimation work)."""
