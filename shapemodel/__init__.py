"""statbody shape modelling: body scans -> one topology (registration) -> statistical body model.

Registration API (see ``docs/registration.md``): ``shapemodel.registration`` (``RegistrationConfig``,
``register_scan``), ``shapemodel.batch`` (``register_dir``), ``shapemodel.template`` (``prepare_template``),
with scan/landmark input in ``shapemodel.io`` / ``shapemodel.landmarks`` and shared mesh helpers in
``shapemodel.geometry``. This package may use ``formats``; it never imports ``statbody`` or ``tracking``.
"""
