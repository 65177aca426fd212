"""The targets the generated code and the product firmware run on, behind one interface.

A control target (:class:`armloop.hil.targets.native_control.ControlTarget`) takes
batches of control-step, gravity, duty and enable vectors and returns the integer outputs;
the HIL checks compare them with the integer reference, 0 LSB. The targets:

* ``native`` / ``native-sanitized`` (:mod:`.native_control`): the generated control step as a
  host shared library, or as an ASan/UBSan executable;
* the integer kernels (pieces, trig, multiplies) natively (:mod:`.native_kernels`);
* ``native-board`` (:mod:`.native_board`): the product firmware's runtime and link layer
  built for the PC, on a pty;
* ``native-board``, ``simavr`` and ``serial`` through the link (:mod:`.pil`): PIL vectors
  through ``PIL_STEP`` frames to the native board, the real ELF on the emulated Uno, or a
  real board. A target that is absent is skipped and the run says so.
"""
