<?xml version="1.0" encoding="utf-8"?>
<!--
  pool: the bottom of a swimming pool seen from above through a wavy water
  surface (scenes/meshes/water.obj: a 6 x 6 grid of flat-shaded triangles
  0.6 above the floor, heights from a few sine waves; dielectric, int_ior
  1.33), lit by a small square area light (0.8 x 0.8) 2.4 above the water. The
  water is a single interface (no walls), the floor a light blue diffuse.
  Tests: SDS transport: the pool-bottom caustic network (L S D E lit through
  the waves) seen through the waves again (L S D S E).
  Photon mapping wins decisively: the floor is lit only through the water, so
  next-event estimation is always blocked and a path tracer must hit the small
  light by BSDF sampling through a refracting surface; photons refract onto
  the floor directly. The caustic seen through the surface (L S D S E) is
  the textbook case for density estimation: path tracing converges there
  only slowly (and with a point light not at all).
  Parameters: res (width = height), spp, integrator, max_depth (64 is
  effectively unlimited).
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
        <float name="fov" value="40"/>
        <float name="near_clip" value="0.001"/>
        <float name="far_clip" value="100"/>
        <transform name="to_world">
            <lookat origin="0, 5, 1.2" target="0, 0, 0" up="0, 1, 0"/>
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

    <!-- Light: 0.8 x 0.8 at (0.6, 3, -0.8), facing down -->
    <shape type="rectangle" id="light">
        <transform name="to_world">
            <scale value="0.4"/>
            <rotate x="1" angle="90"/>
            <translate value="0.6, 3, -0.8"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0, 0, 0"/>
        </bsdf>
        <emitter type="area">
            <rgb name="radiance" value="40, 40, 40"/>
        </emitter>
    </shape>

    <!-- Pool bottom: 8 x 8, facing up -->
    <shape type="rectangle" id="floor">
        <transform name="to_world">
            <scale value="4"/>
            <rotate x="1" angle="-90"/>
        </transform>
        <bsdf type="diffuse">
            <rgb name="reflectance" value="0.55, 0.75, 0.8"/>
        </bsdf>
    </shape>

    <!-- Water surface, normals up (outside = air) -->
    <shape type="obj" id="water">
        <string name="filename" value="meshes/water.obj"/>
        <boolean name="face_normals" value="true"/>
        <transform name="to_world">
            <translate value="0, 0.6, 0"/>
        </transform>
        <bsdf type="dielectric">
            <float name="int_ior" value="1.33"/>
            <float name="ext_ior" value="1.0"/>
        </bsdf>
    </shape>
</scene>
