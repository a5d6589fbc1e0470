<?xml version="1.0" encoding="utf-8"?>
<!--
  glass-of-liquid: a block of milky liquid in the diffuse Cornell room of
  lamp-in-glass.xml (no boxes): a closed cube 0.6 x 0.8 x 0.6 standing on the
  floor, rotated 30 degrees, with a smooth dielectric boundary (int_ior 1.33,
  water) whose interior is a scattering homogeneous medium (sigma_t 5 per unit,
  so 3 mean free paths across; albedo 0.97 / 0.95 / 0.9, a faintly creamy
  white; Henyey-Greenstein phase function, g = 0.5). Outside is vacuum: the
  cube names no exterior medium, the sensor and the light none.
  Lit by a LARGE ceiling light (1.6 x 1.6, radiance 1.5, 12 W) so that
  volpath converges: inside the liquid, light arrives only through the
  dielectric boundary (no next-event estimation through it), i.e. by phase
  function samples that refract out and hit the light.
  Tests: multiple scattering inside a dielectric-bounded medium (subsurface
  transport), total internal reflection at the boundary, refraction into and
  out of a medium, the hg phase function.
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

    <sensor type="perspective">
        <string name="fov_axis" value="smaller"/>
        <float name="fov" value="39.3077"/>
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 0, 3.9" target="0, 0, 0" up="0, 1, 0"/>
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

    <!-- Milky liquid -->
    <medium type="homogeneous" id="milk">
        <float name="sigma_t" value="5"/>
        <rgb name="albedo" value="0.97, 0.95, 0.9"/>
        <phase type="hg">
            <float name="g" value="0.5"/>
        </phase>
    </medium>

    <!-- Room BSDFs (mitsuba.cornell_box() colours) -->
    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.885809, 0.698859, 0.666422"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.105421, 0.37798, 0.076425"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.570068, 0.0430135, 0.0443706"/>
    </bsdf>

    <!-- Walls of the 2 x 2 x 2 room, open towards the camera (+z) -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <rotate x="1" angle="-90"/>
            <translate value="0, -1, 0"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="ceiling">
        <transform name="to_world">
            <rotate x="1" angle="90"/>
            <translate value="0, 1, 0"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="back">
        <transform name="to_world">
            <translate value="0, 0, -1"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="rectangle" id="green-wall">
        <transform name="to_world">
            <rotate y="1" angle="-90"/>
            <translate value="1, 0, 0"/>
        </transform>
        <ref id="green"/>
    </shape>
    <shape type="rectangle" id="red-wall">
        <transform name="to_world">
            <rotate y="1" angle="90"/>
            <translate value="-1, 0, 0"/>
        </transform>
        <ref id="red"/>
    </shape>

    <!-- Light: 1.6 x 1.6 just below the ceiling, facing down -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.8"/>
            <rotate x="1" angle="90"/>
            <translate value="0, 0.99, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0, 0, 0"/>
        </bsdf>
        <emitter type="area">
            <rgb name="radiance" value="1.5, 1.5, 1.5"/>
        </emitter>
    </shape>

    <!-- The liquid: a closed cube (flat faces, outward normals), bottom 0.003 above the floor (no coplanar faces) -->
    <shape type="cube" id="liquid">
        <transform name="to_world">
            <scale value="0.3, 0.4, 0.3"/>
            <rotate y="1" angle="30"/>
            <translate value="0.05, -0.597, -0.1"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.33"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
        <ref id="milk" name="interior"/>
    </shape>
</scene>
