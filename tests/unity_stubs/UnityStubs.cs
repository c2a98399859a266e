// Minimal compile-time stand-ins for the UnityEngine and Unity.InferenceEngine types the bundle's scripts
// use (and OpenCVForUnity's Texture2D helper).  Test-only: they let mcs type-check the scripts; nothing
// here runs.  OpenCV for Unity's own classes come from ksapr/unity_bridge/sim/OpenCVForUnityShim.cs,
// which implements their documented signatures on native OpenCV (and does run, in --simulate).
using System;
using System.Collections.Generic;

namespace UnityEngine
{
    public class Object { }
    public class Component : Object { public Transform transform; }
    public class Behaviour : Component { }
    public class MonoBehaviour : Behaviour { public bool enabled; }
    public static class Debug { public static void LogError(object m) { } }
    public class Texture2D : Object { public int width, height; }
    public class Transform : Component { public Matrix4x4 localToWorldMatrix; }
    public static class Application { public static string streamingAssetsPath = ""; }
    public class HeaderAttribute : Attribute { public HeaderAttribute(string h) { } }
    public struct Vector3 { public float x, y, z; public Vector3(float x, float y, float z) { this.x = x; this.y = y; this.z = z; } public static Vector3 one; }
    public struct Vector4 { public float x, y, z, w; public static implicit operator Vector3(Vector4 v) { return new Vector3(v.x, v.y, v.z); } }
    public struct Quaternion { public float x, y, z, w; public Quaternion(float x, float y, float z, float w) { this.x = x; this.y = y; this.z = z; this.w = w; } }
    public struct Matrix4x4
    {
        public static Matrix4x4 identity;
        public static Matrix4x4 TRS(Vector3 p, Quaternion q, Vector3 s) { throw new NotImplementedException(); }
        public Matrix4x4 inverse { get { throw new NotImplementedException(); } }
        public Quaternion rotation { get { throw new NotImplementedException(); } }
        public Vector4 GetColumn(int i) { throw new NotImplementedException(); }
        public static Matrix4x4 operator *(Matrix4x4 a, Matrix4x4 b) { throw new NotImplementedException(); }
    }
}

namespace UnityEngine.Events
{
    public class UnityEvent<T0> { public void Invoke(T0 a) { } }
    public class UnityEvent<T0, T1, T2> { public void Invoke(T0 a, T1 b, T2 c) { } }
}

namespace Unity.InferenceEngine
{
    public class ModelAsset : UnityEngine.Object { }
    public class Model { }
    public enum BackendType { GPUCompute, CPU, GPUPixel }
    public static class ModelLoader { public static Model Load(ModelAsset a) { throw new NotImplementedException(); } }
    public struct TensorShape { public TensorShape(params int[] d) { } }
    public class Tensor : IDisposable { public void Dispose() { } }
    public class Tensor<T> : Tensor
    {
        public Tensor(TensorShape s, T[] data) { }
        public T[] DownloadToArray() { throw new NotImplementedException(); }
        public void ReadbackRequest() { }
        public bool IsReadbackRequestDone() { return true; }
    }
    public class Worker : IDisposable
    {
        public Worker(Model m, BackendType b) { }
        public void Schedule(params Tensor[] inputs) { }
        public Tensor PeekOutput(string name) { throw new NotImplementedException(); }
        public void Dispose() { }
    }
}

namespace OpenCVForUnity.UnityIntegration
{
    using OpenCVForUnity.CoreModule;
    public static class OpenCVMatUtils { public static void Texture2DToMat(UnityEngine.Texture2D t, Mat m, bool flipAfter = false) { } }
}
