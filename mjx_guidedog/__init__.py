"""mjx_guidedog: a JAX / MuJoCo-MJX stack that teaches a Unitree A1 with a rigid guide-dog harness
to walk beside a person ("Teaching a Robotic Guide Dog to Walk with Human User").

Sub-modules are imported lazily by the code that needs them so that `import mjx_guidedog` stays
cheap (no JAX / MuJoCo start-up cost for tools that only read data files).
"""

__version__ = "0.1.0"
