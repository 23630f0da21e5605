#version 330
// Silhouette anti-aliasing for frames rendered without MSAA. The depth/id pre-pass marks the pixels
// on the near side of a geometric edge (another object or a depth jump behind a neighbour); only
// those are blended (up to half) with their neighbours across the edge, in proportion to the colour
// contrast, approximating their partial coverage. Textures and flat interiors stay sharp.
uniform sampler2D img;
uniform sampler2D geo;          // (depth along the optical axis, object id + 1)
uniform ivec2 size;
out vec4 f_color;
float luma(vec3 c) { return dot(c, vec3(0.299, 0.587, 0.114)); }
// an edge pixel here: a neighbour shows another object or lies clearly behind (depth 0 = sky)
bool edge(vec2 a, vec2 b) {
    return (a.y != b.y || abs(a.x - b.x) > 0.03 * min(a.x, b.x)) && (b.x == 0.0 || (a.x > 0.0 && a.x < b.x));
}
void main() {
    ivec2 p = ivec2(gl_FragCoord.xy);
    ivec2 hi = size - 1;
    ivec2 pn = min(p + ivec2(0, 1), hi), ps = max(p - ivec2(0, 1), ivec2(0));
    ivec2 pe = min(p + ivec2(1, 0), hi), pw = max(p - ivec2(1, 0), ivec2(0));
    vec2 g = texelFetch(geo, p, 0).xy;
    bool ev = edge(g, texelFetch(geo, pn, 0).xy) || edge(g, texelFetch(geo, ps, 0).xy);
    bool eh = edge(g, texelFetch(geo, pe, 0).xy) || edge(g, texelFetch(geo, pw, 0).xy);
    vec3 c = texelFetch(img, p, 0).rgb;
    if (!(ev || eh)) { f_color = vec4(c, 1.0); return; }
    vec3 n = texelFetch(img, pn, 0).rgb, s = texelFetch(img, ps, 0).rgb;
    vec3 e = texelFetch(img, pe, 0).rgb, w = texelFetch(img, pw, 0).rgb;
    vec3 across = ev && eh ? 0.25 * (n + s + e + w) : (ev ? 0.5 * (n + s) : 0.5 * (e + w));
    float k = clamp(abs(luma(across) - luma(c)) * 6.0, 0.0, 0.5);
    f_color = vec4(mix(c, across, k), 1.0);
}
