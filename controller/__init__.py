"""The robust passive impedance controller: Eq. (14), the passivity valve Eqs. (8)-(12), storage S.

Plain numerics on Python floats; the model estimate is the arm model of ``plant`` with the
controller's own parameters.
"""
