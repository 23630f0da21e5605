// the camera response, pasted into shaders at their #CAMERA line
uniform vec3 gain;              // exposure * white balance
uniform float inv_gamma;
// Linear scene radiance to the encoded pixel value: exposure, white balance, clipping, gamma.
vec3 camera_response(vec3 lin) {
    return pow(clamp(lin * gain, 0.0, 1.0), vec3(inv_gamma));
}
