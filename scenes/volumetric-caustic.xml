<?xml version="1.0" encoding="utf-8"?>
<!--
  volumetric-caustic: a glass sphere (radius 0.4, int_ior 1.5, centre 1.5 above
  the floor) in thin fog (sigma_t 0.2 per unit, albedo 0.8, isotropic), lit
  from straight above by a small spherical lamp (radius 0.06, 1.35 above the
  sphere's centre) in a black tube that makes it a spot light: a cone of
  half-angle 16 degrees, about the 17 degrees the glass sphere subtends from
  it (an area light, not a delta spot light: with a point-like light in a
  scattering medium, next-event estimation from nearby medium points has
  infinite variance, 1/r^2, and no volpath reference converges). The sphere
  focuses the beam into a bright cone
  in the fog below it (focus about 0.4 above the floor, a ball lens with strong
  spherical aberration) and a caustic on the floor, inside the sphere's shadow;
  the edge of the beam that misses the sphere lights a thin ring around the
  shadow. Closed 3 x 3 x 5 diffuse room (floor y = 0, ceiling y = 3, grey
  walls), the camera inside it, 3.3 in front of the sphere.
  The fog fills the whole room: the sensor, the lamp's exterior and the glass
  sphere's exterior reference it; the dielectric sphere has no interior
  medium (glass). Walls and the shade name no medium (opaque: a reflected ray
  stays in the fog).
  Tests: the volumetric caustic L S S V ... E and the surface caustic
  L S S D ... E of a small light in a medium. A camera-side integrator
  (path, volpath) reaches the lamp through the glass only by phase-function
  or BSDF samples that refract onto it (next-event estimation is blocked by
  the glass): the caustic cone and the floor caustic come out as rare
  fireflies, which photon mapping renders for free (see the reference's
  sidecar note).
  Parameters: res (width = height), spp, integrator, max_depth (64 is
  effectively unlimited with Russian roulette).
-->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="integrator" value="sppm"/>
    <default name="max_depth" value="64"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <!-- The fog: mean free path 5 units -->
    <medium type="homogeneous" id="fog">
        <float name="sigma_t" value="0.2"/>
        <float name="albedo" value="0.8"/>
        <phase type="isotropic"/>
    </medium>

    <sensor type="perspective">
        <ref id="fog" name="medium"/>
        <string name="fov_axis" value="smaller"/>
        <float name="fov" value="50"/>
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 1.4, 3.3" target="0, 1.3, 0" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$res"/>
            <integer name="height" value="$res"/>
            <string name="pixel_format" value="rgb"/>
            <string name="component_format" value="float32"/>
            <rfilter type="box"/>
        </film>
    </sensor>

    <!-- Light: a small spherical lamp (radius 0.06, radiance 2650: intensity
         L pi r^2 = 30 in every direction) inside a black open tube (the
         shade, radius 0.13, from 0.45 below the lamp's centre up to the
         ceiling), so light leaves downwards only, in a cone of half-angle
         16 degrees (penumbra 9 to 23 degrees) around the sphere (17 degrees). -->
    <shape type="sphere" id="light">
        <point name="center" value="0, 2.85, 0"/>
        <float name="radius" value="0.06"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0, 0, 0"/>
        </bsdf>
        <ref id="fog" name="exterior"/>
        <emitter type="area">
            <rgb name="radiance" value="2650, 2650, 2650"/>
        </emitter>
    </shape>
    <shape type="cylinder" id="shade">
        <point name="p0" value="0, 2.4, 0"/>
        <point name="p1" value="0, 3, 0"/>
        <float name="radius" value="0.13"/>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0, 0, 0"/>
        </bsdf>
    </shape>

    <shape type="sphere" id="glass-sphere">
        <point name="center" value="0, 1.5, 0"/>
        <float name="radius" value="0.4"/>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
        <ref id="fog" name="exterior"/>
    </shape>

    <!-- Room: x in [-1.5, 1.5], y in [0, 3], z in [-1.5, 3.5] -->
    <bsdf type="diffuse" id="floor-white">
        <rgb name="reflectance" value="0.75, 0.75, 0.75"/>
    </bsdf>
    <bsdf type="diffuse" id="grey">
        <rgb name="reflectance" value="0.4, 0.4, 0.4"/>
    </bsdf>
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="1.5, 2.5, 1"/>
            <rotate x="1" angle="-90"/>
            <translate value="0, 0, 1"/>
        </transform>
        <ref id="floor-white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <scale value="1.5, 2.5, 1"/>
            <rotate x="1" angle="90"/>
            <translate value="0, 3, 1"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world">
            <scale value="1.5, 1.5, 1"/>
            <translate value="0, 1.5, -1.5"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle" id="front">
        <transform name="to_world">
            <scale value="1.5, 1.5, 1"/>
            <rotate y="1" angle="180"/>
            <translate value="0, 1.5, 3.5"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle" id="left">
        <transform name="to_world">
            <scale value="2.5, 1.5, 1"/>
            <rotate y="1" angle="90"/>
            <translate value="-1.5, 1.5, 1"/>
        </transform>
        <ref id="grey"/>
    </shape>
    <shape type="rectangle" id="right">
        <transform name="to_world">
            <scale value="2.5, 1.5, 1"/>
            <rotate y="1" angle="-90"/>
            <translate value="1.5, 1.5, 1"/>
        </transform>
        <ref id="grey"/>
    </shape>
</scene>
