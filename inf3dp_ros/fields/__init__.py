"""Implicit fields (paper section 4): SIREN networks, differential operators, losses and training.

Every field is a :class:`~inf3dp_ros.fields.base.ScalarField` (or a vector field for the quaternion field)
working on points in the normalised cube [-1, 1]^3.
"""
