"""The system's maths: the arm (closed forms and chains), the state layout, sensors, the reference path, the
control law. Pure functions of arrays that know no scenario (robustrack.config.build makes them from one).
"""
