<?xml version="1.0" encoding="utf-8"?>
<!--
  torus-in-glass: a diffuse orange torus (scenes/meshes/torus.obj, flat
  shaded) inside a glass cube (int_ior 1.5) standing on the floor of the
  Cornell room of cornell-box.xml (with its ceiling light, no boxes).
  Tests: diffuse surfaces seen and lit only through glass (S D S paths: the
  torus is lit through the cube's faces and seen through them), plus the
  cube's caustic on the floor.
  Photon mapping wins on the torus and the caustic: for those points,
  next-event estimation is blocked by the glass and only the rare BSDF sample
  that refracts onto the light contributes to a path tracer.
  Parameters: res (width = height), spp, integrator, max_depth (64 is
  effectively unlimited; total internal reflection in the cube makes long
  paths common).
-->
<scene version="3.0.0">
    <default name="res" value="128"/>
    <default name="spp" value="16"/>
    <default name="integrator" value="photonmapper"/>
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

    <!-- Light: 0.46 x 0.38 rectangle just below the ceiling, facing down -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.23, 0.19, 0.19"/>
            <rotate x="1" angle="90"/>
            <translate value="0, 0.99, 0.01"/>
        </transform>
        <ref id="white"/>
        <emitter type="area">
            <rgb name="radiance" value="18.387, 13.9873, 6.75357"/>
        </emitter>
    </shape>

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

    <!-- Glass cube of side 0.7 on the floor, turned 30 degrees -->
    <shape type="cube" id="glass-cube">
        <transform name="to_world">
            <scale value="0.35"/>
            <rotate y="1" angle="30"/>
            <translate value="0.05, -0.649, 0"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.5"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>

    <!-- Torus (bounding radius 0.28 inside the cube's 0.35) tilted towards the camera -->
    <shape type="obj" id="torus">
        <string name="filename" value="meshes/torus.obj"/>
        <boolean name="face_normals" value="true"/>
        <transform name="to_world">
            <scale value="0.2"/>
            <rotate x="1" angle="55"/>
            <rotate y="1" angle="-20"/>
            <translate value="0.05, -0.649, 0"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.8, 0.35, 0.08"/>
        </bsdf>
    </shape>
</scene>
