"""Planning: 3-DOF vehicle model, uncertainty-aware potential fields, MPC (PUADM) and the baseline."""
