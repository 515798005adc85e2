"""Rig assembly: everything that turns a rig configuration into connected-on-demand devices.

- `bundle`: `Rig`, what the orchestrator holds (devices, clock, models, poses, planner; `SimParts` on simulated
  rigs); a context manager that owns its devices and world.
- `motion`: the arms' models, the pose solver and the planner, shared by every backend.
- `sim`: the simulated lab (`SimRigConfig`, `build_sim_rig`, commissioning of the load cells).
- `sim_kst`: the simulated lab with both arms behind the KST protocol on loopback (`build_sim_kst_rig`).
- `lab`: rig files of real labs (`LabRigConfig`, `build_lab_rig`).
- `kst_emulator`: the `kst-emulator` console script (one arm of a simulated rig served over KST).

The description of the lab (`drivers.description`), the simulated world (`drivers.sim`) and the devices (`drivers.arm`,
`drivers.camera`, `drivers.loadlogger`, `drivers.operator`) sit below this package and never import it.
"""
