"""The true plant: a planar 2-link arm (Table 1 of the paper) and a unilateral Kelvin-Voigt wall.

Plain numerics on Python floats; no FMI and nothing else of the project is imported here.
"""
