// What the page's 3D view uses of three.js, bundled into service/static/vendor/three-viewer.min.js
// by scripts/build_web_vendor.sh (tree-shaken, minified; three.js is MIT, its licence beside the file).
export {
  AmbientLight, Box3, Color, DirectionalLight, Group, MathUtils, PerspectiveCamera, Scene, SRGBColorSpace,
  TextureLoader, Vector3, WebGLRenderer,
} from 'three';
export { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
