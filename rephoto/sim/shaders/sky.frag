#version 330
uniform mat3 ray_mat;           // pixel (u, v, 1) -> world ray direction
uniform vec3 sky_zenith; uniform vec3 sky_horizon; uniform vec3 sun_dir; uniform vec3 sun_rad;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_geo;
#CAMERA
void main() {
    vec3 d = normalize(ray_mat * vec3(gl_FragCoord.xy - 0.5, 1.0));
    float up = -d.z;
    vec3 sky = up >= 0.0 ? mix(sky_horizon, sky_zenith, sqrt(up)) : sky_horizon * (1.0 + 0.5 * up);
    float c = max(dot(d, sun_dir), 0.0);
    sky += sun_rad * (3.0 * pow(c, 600.0) + 0.15 * pow(c, 8.0));
    f_color = vec4(camera_response(sky), 1.0);
    f_geo = vec2(0.0);
}
