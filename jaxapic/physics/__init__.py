"""What acts on the grid: walls (`boundary`), the MPM stress force (`forces`), the pressure projection of
incompressible liquids (`fluid`) and the CFL guard (`stability`)."""
