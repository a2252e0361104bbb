"""The phantom's default anatomy and its angle convention, without the mechanics (cheap to import).

Reference radii of a normal adult left ventricle at mid-cavity in diastole: endocardium 25 mm,
epicardium 35 mm (a 10 mm wall).

Angles are in degrees in the image plane, measured from the image's +x axis (columns, rightward)
turning towards +y (rows, downward). In the radiological display of a short-axis slice the
patient's left is on the image's right and anterior is up, so 0 = lateral, 90 = inferior,
180 = septal (the right ventricle's side, where ``--realistic`` draws it) and 270 = anterior.
"""

ENDO_RADIUS_MM, EPI_RADIUS_MM = 25.0, 35.0
# The cycle phantom's beat: about 70 per minute, sampled like a clinical cine (25 frames).
CYCLE_DURATION_S, CYCLE_FRAMES = 0.85, 25

ANGLE_CONVENTION = ("degrees from the image's +x axis (rightward) towards +y (downward): in the radiological "
                    "display 0 = lateral, 90 = inferior, 180 = septal (the RV side with --realistic), 270 = anterior")


def wall_region(angle_deg: float) -> str:
    """The anatomical name of a direction in the convention above (six 60-degree sectors, AHA-like).

    The sectors are centred on the six mid-ventricular AHA segments: anterior 270, anterolateral 330,
    inferolateral 30, inferior 90, inferoseptal 150, anteroseptal 210.
    """
    names = ("inferolateral", "inferior", "inferoseptal", "anteroseptal", "anterior", "anterolateral")
    return names[int(((angle_deg % 360.0) + 0.0) // 60.0) % 6]
