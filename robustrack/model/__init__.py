"""The system's maths: the arm (closed forms and chains), the state layout, sensors, the reference path, the
control law and the uncertainty box. Pure functions of arrays, no scenario files.
"""
