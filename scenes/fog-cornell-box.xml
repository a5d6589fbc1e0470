<?xml version="1.0" encoding="utf-8"?>
<!--
  fog-cornell-box: cornell-box.xml (same geometry, colours, light and camera)
  filled with homogeneous fog: sigma_t 0.3 per unit (0.6 across the 2-unit
  box, 1.47 from the camera to the back wall, transmittance 0.23), albedo 0.8,
  isotropic phase function. The fog is unbounded: it fills the room and the
  space between the camera and the open front of the box.
  The medium is declared once and referenced by the sensor (the camera sits in
  the fog) and by the light's rectangle as both its exterior and its interior
  (emitted light leaves the front face into the fog; light reflected off the
  rectangle's back face stays in the fog too). Walls and boxes are opaque and
  name no medium: a ray they reflect stays in the medium it came from.
  Tests: single and multiple scattering in a medium that fills the scene, next
  to the diffuse interreflection of the control scene; volpath converges
  everywhere (no specular surfaces), so this is the media control scene.
  Parameters: res (width = height), spp, integrator, max_depth (64 is
  effectively unlimited with Russian roulette: surface albedo <= 0.89 and
  medium albedo 0.8).
-->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="integrator" value="sppm"/>
    <default name="max_depth" value="64"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <!-- The fog: mean free path 3.3 units -->
    <medium type="homogeneous" id="fog">
        <float name="sigma_t" value="0.3"/>
        <float name="albedo" value="0.8"/>
        <phase type="isotropic"/>
    </medium>

    <!-- Sensor: as mitsuba.cornell_box(), but box filter; it sits in the fog -->
    <sensor type="perspective">
        <ref id="fog" name="medium"/>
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

    <!-- BSDFs -->
    <bsdf type="diffuse" id="white">
        <rgb name="reflectance" value="0.885809, 0.698859, 0.666422"/>
    </bsdf>
    <bsdf type="diffuse" id="green">
        <rgb name="reflectance" value="0.105421, 0.37798, 0.076425"/>
    </bsdf>
    <bsdf type="diffuse" id="red">
        <rgb name="reflectance" value="0.570068, 0.0430135, 0.0443706"/>
    </bsdf>

    <!-- Light: 0.46 x 0.38 rectangle just below the ceiling, facing down -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.23, 0.19, 0.19"/>
            <rotate x="1" angle="90"/>
            <translate value="0, 0.99, 0.01"/>
        </transform>
        <ref id="white"/>
        <ref id="fog" name="exterior"/>
        <ref id="fog" name="interior"/>
        <emitter type="area">
            <rgb name="radiance" value="18.387, 13.9873, 6.75357"/>
        </emitter>
    </shape>

    <!-- Walls -->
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

    <!-- Boxes -->
    <shape type="cube" id="small-box">
        <transform name="to_world">
            <scale value="0.3"/>
            <rotate y="1" angle="-17"/>
            <translate value="0.335, -0.7, 0.38"/>
        </transform>
        <ref id="white"/>
    </shape>
    <shape type="cube" id="large-box">
        <transform name="to_world">
            <scale value="0.3, 0.61, 0.3"/>
            <rotate y="1" angle="18.25"/>
            <translate value="-0.33, -0.4, -0.28"/>
        </transform>
        <ref id="white"/>
    </shape>
</scene>
