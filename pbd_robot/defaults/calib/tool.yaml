# pbd-robot teaching tool (the paper's design: Eissa, Atia, Roman 2020, section 3.1).
#
# Five matt white spheres of diameters 12, 16, 20, 24 and 28 mm (off-the-shelf POM or
# painted wooden balls). Their centres lie on an imaginary sphere of radius 67 mm whose
# centre is 37 mm behind the pointer tip, on the pointer axis.
#
# Tool frame: origin at the pointer tip, +z along the pointer towards the work, so the
# imaginary sphere's centre is at (0, 0, -37 mm) and all markers sit on the cap away
# from the work, facing cameras above or beside the cell.
#
# Why this layout:
# - radii differ by 2 mm (2 to 3 px at 1 m), so the size alone already sorts most
#   circles, and the 3-D size from triangulation sorts them at any depth;
# - the polar angles (25, 42, 58, 70, 80 degrees from the axis) spread the markers in
#   height: the centres are far from coplanar (smallest spread 38 mm), so the sphere
#   fit and the rotation are well posed;
# - the azimuths were chosen (seeded search) so that the ten distances between centres
#   differ pairwise by >= 4.8 mm: any three markers seen form a triangle of their own,
#   which identifies them without the sizes and rejects reflections;
# - sphere surfaces are >= 23 mm apart and >= 10 mm off the pointer shaft, so
#   circles stay apart in the images from most directions facing the cameras.
#
# center_m = (0, 0, -0.037) + 0.067 * (sin t cos a, sin t sin a, -cos t), (t, a) in degrees:
# 1: (25, 138)  2: (70, 354)  3: (58, 154)  4: (80, 196)  5: (42, 254), rounded to 1 um.
format: pbd-robot.tool
version: 1
name: pbd-robot teaching tool, 5 spheres on R67, tip 37
markers:
  - {id: 1, radius_m: 0.006, center_m: [-0.021042, 0.018947, -0.097723]}
  - {id: 2, radius_m: 0.008, center_m: [0.062615, -0.006581, -0.059915]}
  - {id: 3, radius_m: 0.010, center_m: [-0.051069, 0.024908, -0.072505]}
  - {id: 4, radius_m: 0.012, center_m: [-0.063426, -0.018187, -0.048634]}
  - {id: 5, radius_m: 0.014, center_m: [-0.012357, -0.043095, -0.086791]}
# The switch sphere (optional): a 8 mm matt white ball on a rod from the hub, beside the
# shaft where the thumb of the hand holding the tool rests. The thumb covers it to switch
# the process on and lifts off it to switch it off (`teach --switch-events process_on,process_off`).
# It is never used for the pose: smaller than 0.8 x the smallest marker (so the marker
# search never takes it for one), >= 5 mm from every marker.
switch: {radius_m: 0.004, center_m: [-0.020, 0.014, -0.034]}
