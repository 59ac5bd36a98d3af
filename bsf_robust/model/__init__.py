"""The model layer (SPEC sections 2 and 3): the paper's equations as one CasADi function
(``equations``), typed parameter sets with units and sources (``parameters``), daily
schedules, the compiled simulators (``simulate``, ``compiled``), the measurement equation
and its noise (``observation``) and census data with the synthetic generator and its
reference worlds (``census``). Nothing here knows of inference or decisions."""
